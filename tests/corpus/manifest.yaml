# The malformed-scenario corpus: per file, the exit code of 'safeform validate' and the
# field (or line, column) its one-line message names. Written by make_corpus.py.
scenarios:
- file: 000_alias_bomb.yaml
  exit: 2
  field: line 6, column
  needles:
  - alias
- file: 001_alias_bomb_in_scenario.yaml
  exit: 2
  field: line
  needles:
  - alias
- file: 002_recursive_alias.yaml
  exit: 2
  field: line 2, column
  needles:
  - recursive
- file: 003_undefined_alias.yaml
  exit: 2
  field: line 2, column
  needles:
  - alias
- file: 004_deep_flow_list_100000.yaml
  exit: 2
  field: line 2, column
  needles:
  - nest
- file: 005_deep_block_list_200.yaml
  exit: 2
  field: line
  needles:
  - nest
- file: 006_deep_mapping_100.yaml
  exit: 2
  field: line
  needles:
  - nest
- file: 007_python_object_tag.yaml
  exit: 2
  field: line 1, column
  needles:
  - tag
- file: 008_python_name_tag.yaml
  exit: 2
  field: line
  needles:
  - tag
- file: 009_custom_tag.yaml
  exit: 2
  field: line
  needles:
  - tag
- file: 010_two_documents.yaml
  exit: 2
  field: line
  needles:
  - document
- file: 011_tab_indentation.yaml
  exit: 2
  field: line
  needles:
  - not valid YAML
- file: 012_bad_indentation.yaml
  exit: 2
  field: line
  needles:
  - not valid YAML
- file: 013_unclosed_flow_mapping.yaml
  exit: 2
  field: line
  needles:
  - not valid YAML
- file: 014_unclosed_quote.yaml
  exit: 2
  field: line
  needles:
  - not valid YAML
- file: 015_duplicate_top_key.yaml
  exit: 2
  field: line
  needles:
  - twice
- file: 016_duplicate_nested_key.yaml
  exit: 2
  field: line
  needles:
  - twice
- file: 017_list_as_key.yaml
  exit: 2
  field: line 1, column
  needles:
  - key
- file: 018_mapping_as_key.yaml
  exit: 2
  field: line 1, column
  needles:
  - key
- file: 019_bad_merge.yaml
  exit: 2
  field: line
  needles:
  - merge
- file: 020_empty_file.yaml
  exit: 2
  field: ''
  needles:
  - empty
- file: 021_only_comments.yaml
  exit: 2
  field: ''
  needles:
  - empty
- file: 022_scalar_document.yaml
  exit: 2
  field: ''
  needles:
  - mapping
- file: 023_list_document.yaml
  exit: 2
  field: ''
  needles:
  - mapping
- file: 024_null_bytes.yaml
  exit: 2
  field: ''
  needles:
  - YAML
- file: 025_dt_true.yaml
  exit: 2
  field: simulation.dt
  needles: []
- file: 026_t_max_yes.yaml
  exit: 2
  field: simulation.t_max
  needles: []
- file: 027_gamma_string.yaml
  exit: 2
  field: planner.gamma
  needles:
  - fast
- file: 028_gamma_quoted_number.yaml
  exit: 2
  field: planner.gamma
  needles: []
- file: 029_seed_true.yaml
  exit: 2
  field: planner.seed
  needles: []
- file: 030_seed_float.yaml
  exit: 2
  field: planner.seed
  needles: []
- file: 031_record_every_float.yaml
  exit: 2
  field: simulation.record_every
  needles: []
- file: 032_segmentation_string.yaml
  exit: 2
  field: planner.segmentation
  needles: []
- file: 033_segmentation_number.yaml
  exit: 2
  field: planner.segmentation
  needles: []
- file: 034_v_max_bool_component.yaml
  exit: 2
  field: limits.v_max[1]
  needles: []
- file: 035_goal_string_component.yaml
  exit: 2
  field: goal[1]
  needles: []
- file: 036_claim_about_bool.yaml
  exit: 2
  field: paper_claims[0].about
  needles: []
- file: 037_max_obstacle_rows_bool.yaml
  exit: 2
  field: filter.max_obstacle_rows
  needles: []
- file: 038_seed_negative.yaml
  exit: 2
  field: planner.seed
  needles: []
- file: 039_seed_huge.yaml
  exit: 2
  field: planner.seed
  needles: []
- file: 040_max_iter_1e12.yaml
  exit: 2
  field: filter.max_iter
  needles: []
- file: 041_max_iter_int_1e12.yaml
  exit: 2
  field: filter.max_iter
  needles: []
- file: 042_t_max_1e9_steps.yaml
  exit: 2
  field: simulation.t_max
  needles:
  - record_every
  - GiB
- file: 043_t_max_1e9_steps_dt.yaml
  exit: 2
  field: simulation.t_max
  needles:
  - record_every
- file: 044_t_max_1e300.yaml
  exit: 2
  field: simulation.t_max
  needles: []
- file: 045_t_max_1e400.yaml
  exit: 2
  field: simulation.t_max
  needles: []
- file: 046_goal_1e308.yaml
  exit: 2
  field: goal[0]
  needles: []
- file: 047_goal_negative_1e308.yaml
  exit: 2
  field: goal[1]
  needles: []
- file: 048_v_max_1e308.yaml
  exit: 2
  field: limits.v_max[0]
  needles: []
- file: 049_a_max_1e308.yaml
  exit: 2
  field: limits.a_max[2]
  needles: []
- file: 050_initial_position_1e308.yaml
  exit: 2
  field: agents[0].initial_position[0]
  needles: []
- file: 051_offset_1e300.yaml
  exit: 2
  field: agents[0].offset[1]
  needles: []
- file: 052_radius_1e308.yaml
  exit: 2
  field: obstacles[0].radius
  needles: []
- file: 053_k_att_1e308.yaml
  exit: 2
  field: planner.k_att
  needles: []
- file: 054_hold_after_arrival_1e300.yaml
  exit: 2
  field: simulation.hold_after_arrival
  needles: []
- file: 055_R_C_1e308.yaml
  exit: 2
  field: limits.R_C
  needles: []
- file: 056_tau_huge_unchecked.yaml
  exit: 2
  field: planner.tau
  needles: []
- file: 057_nan_value.yaml
  exit: 2
  field: limits.v_max[0]
  needles:
  - finite
- file: 058_infinity.yaml
  exit: 2
  field: planner.k_att
  needles: []
- file: 059_negative_v_max.yaml
  exit: 2
  field: limits.v_max[1]
  needles: []
- file: 060_zero_a_max.yaml
  exit: 2
  field: limits.a_max[2]
  needles: []
- file: 061_vector_too_long.yaml
  exit: 2
  field: agents[1].initial_position
  needles: []
- file: 062_vector_too_short.yaml
  exit: 2
  field: agents[1].initial_position
  needles: []
- file: 063_vector_is_mapping.yaml
  exit: 2
  field: goal
  needles: []
- file: 064_string_for_vector.yaml
  exit: 2
  field: limits.v_max
  needles: []
- file: 065_unknown_top_level_key.yaml
  exit: 2
  field: colour
  needles:
  - unknown key
- file: 066_unknown_nested_key.yaml
  exit: 2
  field: limits.range_pair
  needles:
  - unknown key
- file: 067_typo_in_key.yaml
  exit: 2
  field: limits.v_maxx
  needles: []
- file: 068_missing_goal.yaml
  exit: 2
  field: goal
  needles:
  - missing
- file: 069_missing_limits.yaml
  exit: 2
  field: limits
  needles:
  - missing
- file: 070_missing_planner.yaml
  exit: 2
  field: planner
  needles:
  - missing
- file: 071_missing_simulation.yaml
  exit: 2
  field: simulation
  needles:
  - missing
- file: 072_missing_topology.yaml
  exit: 2
  field: topology
  needles:
  - missing
- file: 073_missing_alpha.yaml
  exit: 2
  field: planner.alpha
  needles:
  - missing
- file: 074_missing_dt.yaml
  exit: 2
  field: simulation.dt
  needles:
  - missing
- file: 075_agents_empty.yaml
  exit: 2
  field: agents
  needles: []
- file: 076_agents_not_list.yaml
  exit: 2
  field: agents
  needles: []
- file: 077_agent_name_space.yaml
  exit: 2
  field: agents[0].name
  needles: []
- file: 078_agent_name_too_long.yaml
  exit: 2
  field: agents[0].name
  needles: []
- file: 079_agent_name_empty.yaml
  exit: 2
  field: agents[0].name
  needles: []
- file: 080_agent_role_captain.yaml
  exit: 2
  field: agents[0].role
  needles: []
- file: 081_scenario_name_slash.yaml
  exit: 2
  field: name
  needles: []
- file: 082_scenario_name_empty.yaml
  exit: 2
  field: name
  needles: []
- file: 083_description_number.yaml
  exit: 2
  field: description
  needles: []
- file: 084_edge_three_names.yaml
  exit: 2
  field: topology.edges[0]
  needles: []
- file: 085_edges_not_list.yaml
  exit: 2
  field: topology.edges
  needles: []
- file: 086_range_pairs_some.yaml
  exit: 2
  field: limits.range_pairs
  needles: []
- file: 087_R_S_negative.yaml
  exit: 2
  field: limits.R_S
  needles: []
- file: 088_R_C_zero.yaml
  exit: 2
  field: limits.R_C
  needles: []
- file: 089_alpha_one.yaml
  exit: 2
  field: planner.alpha
  needles: []
- file: 090_alpha_zero.yaml
  exit: 2
  field: planner.alpha
  needles: []
- file: 091_gamma_zero.yaml
  exit: 2
  field: planner.gamma
  needles: []
- file: 092_tau_negative.yaml
  exit: 2
  field: planner.tau
  needles: []
- file: 093_tau_string.yaml
  exit: 2
  field: planner.tau
  needles: []
- file: 094_d0_zero.yaml
  exit: 2
  field: planner.d0
  needles: []
- file: 095_lambda_negative.yaml
  exit: 2
  field: planner.lambda
  needles: []
- file: 096_subgoal_tolerance_zero.yaml
  exit: 2
  field: planner.subgoal_tolerance
  needles: []
- file: 097_protocol_7.yaml
  exit: 2
  field: planner.protocol
  needles: []
- file: 098_planner_kind_rrt.yaml
  exit: 2
  field: planner.kind
  needles: []
- file: 099_apf_magic.yaml
  exit: 2
  field: planner.apf
  needles: []
- file: 100_mpc_horizon_1.yaml
  exit: 2
  field: planner.mpc.horizon
  needles: []
- file: 101_mpc_solver_cplex.yaml
  exit: 2
  field: planner.mpc.solver
  needles: []
- file: 102_mpc_step_zero.yaml
  exit: 2
  field: planner.mpc.step
  needles: []
- file: 103_dt_zero.yaml
  exit: 2
  field: simulation.dt
  needles: []
- file: 104_dt_negative.yaml
  exit: 2
  field: simulation.dt
  needles: []
- file: 105_t_max_negative.yaml
  exit: 2
  field: simulation.t_max
  needles: []
- file: 106_t_max_below_dt.yaml
  exit: 2
  field: simulation.t_max
  needles: []
- file: 107_record_every_zero.yaml
  exit: 2
  field: simulation.record_every
  needles: []
- file: 108_goal_tolerance_zero.yaml
  exit: 2
  field: simulation.goal_tolerance
  needles: []
- file: 109_hold_negative.yaml
  exit: 2
  field: simulation.hold_after_arrival
  needles: []
- file: 110_filter_kind_magic.yaml
  exit: 2
  field: filter.kind
  needles: []
- file: 111_clamp_reading_loose.yaml
  exit: 2
  field: filter.clamp_reading
  needles: []
- file: 112_kappa_zero.yaml
  exit: 2
  field: filter.kappa
  needles: []
- file: 113_kappa_two.yaml
  exit: 2
  field: filter.kappa
  needles: []
- file: 114_eps_one.yaml
  exit: 2
  field: filter.eps
  needles: []
- file: 115_max_obstacle_rows_zero.yaml
  exit: 2
  field: filter.max_obstacle_rows
  needles: []
- file: 116_max_obstacle_rows_100.yaml
  exit: 2
  field: filter.max_obstacle_rows
  needles: []
- file: 117_max_iter_five.yaml
  exit: 2
  field: filter.max_iter
  needles: []
- file: 118_braking_fraction_zero.yaml
  exit: 2
  field: filter.braking_fraction
  needles: []
- file: 119_obstacle_type_cone.yaml
  exit: 2
  field: obstacles[0]
  needles:
  - cone
- file: 120_obstacle_without_type.yaml
  exit: 2
  field: obstacles[0]
  needles: []
- file: 121_sphere_radius_zero.yaml
  exit: 2
  field: obstacles[0].radius
  needles: []
- file: 122_sphere_radius_negative.yaml
  exit: 2
  field: obstacles[0].radius
  needles: []
- file: 123_box_size_negative.yaml
  exit: 2
  field: obstacles[0].size[1]
  needles: []
- file: 124_box_rpy_two.yaml
  exit: 2
  field: obstacles[0].rpy
  needles: []
- file: 125_cylinder_height_zero.yaml
  exit: 2
  field: obstacles[0].height
  needles: []
- file: 126_obstacles_not_list.yaml
  exit: 2
  field: obstacles
  needles: []
- file: 127_claim_two_tests.yaml
  exit: 2
  field: paper_claims[0]
  needles:
  - exactly one
- file: 128_claim_unknown_quantity.yaml
  exit: 2
  field: paper_claims[0].quantity
  needles: []
- file: 129_claim_rel_tol_zero.yaml
  exit: 2
  field: paper_claims[0].rel_tol
  needles: []
- file: 130_claim_source_empty.yaml
  exit: 2
  field: paper_claims[0].source
  needles: []
- file: 131_two_leaders.yaml
  exit: 2
  field: agents
  needles:
  - leader
- file: 132_no_leader.yaml
  exit: 2
  field: agents
  needles:
  - leader
- file: 133_leader_offset_not_zero.yaml
  exit: 2
  field: agents[3].offset
  needles: []
- file: 134_duplicate_agent_name.yaml
  exit: 2
  field: agents[1].name
  needles:
  - unique
- file: 135_edge_unknown_agent.yaml
  exit: 2
  field: topology.edges[5]
  needles:
  - F9
- file: 136_self_loop.yaml
  exit: 2
  field: topology.edges[5]
  needles:
  - self-loop
- file: 137_duplicate_edge.yaml
  exit: 2
  field: topology.edges[5]
  needles:
  - twice
- file: 138_disconnected.yaml
  exit: 2
  field: topology.edges
  needles:
  - connected
- file: 139_tau_past_bound.yaml
  exit: 2
  field: planner.tau
  needles:
  - stability bound
- file: 140_tau_not_multiple_of_dt.yaml
  exit: 2
  field: planner.tau
  needles:
  - dt
- file: 141_agent_inside_obstacle.yaml
  exit: 2
  field: agents[1].initial_position
  needles: []
- file: 142_offsets_too_close.yaml
  exit: 2
  field: agents[1].offset
  needles:
  - 2 R_S
- file: 143_formation_exceeds_R_C.yaml
  exit: 2
  field: agents[2].offset
  needles:
  - R_C
- file: 144_agents_start_too_close.yaml
  exit: 2
  field: agents[1].initial_position
  needles: []
- file: 145_agents_start_beyond_R_C.yaml
  exit: 2
  field: agents[1].initial_position
  needles:
  - R_C
- file: 146_R_C_not_above_2_R_S.yaml
  exit: 2
  field: limits.R_C
  needles:
  - 2 R_S
- file: 147_goal_inside_obstacle.yaml
  exit: 2
  field: goal
  needles:
  - obstacles[8]
- file: 148_two_agents_head_on_same_start.yaml
  exit: 2
  field: agents[1].initial_position
  needles: []
- file: 149_mesh_parent_path.yaml
  exit: 2
  field: obstacles[0].file
  needles:
  - outside
  - --allow-outside-meshes
- file: 150_mesh_absolute_path.yaml
  exit: 2
  field: obstacles[0].file
  needles:
  - outside
- file: 151_mesh_home_path.yaml
  exit: 2
  field: obstacles[0].file
  needles:
  - outside
- file: 152_mesh_missing_file.yaml
  exit: 2
  field: obstacles[0].file
  needles: []
runs:
- damage: no_folder
  exit: 2
  needle: no such run folder
- damage: folder_is_file
  exit: 2
  needle: not a folder
- damage: no_trajectory
  exit: 2
  needle: trajectory.npz
- damage: no_scenario
  exit: 2
  needle: scenario.yaml
- damage: trajectory_is_folder
  exit: 2
  needle: trajectory.npz
- damage: trajectory_empty_file
  exit: 2
  needle: trajectory.npz
- damage: trajectory_random_bytes
  exit: 2
  needle: not an npz
- damage: trajectory_pickle
  exit: 2
  needle: trajectory.npz
- damage: trajectory_truncated
  exit: 2
  needle: trajectory.npz
- damage: trajectory_flipped_bytes
  exit: 2
  needle: trajectory.npz
- damage: trajectory_zip_of_text
  exit: 2
  needle: trajectory.npz
- damage: trajectory_object_array
  exit: 2
  needle: trajectory.npz
- damage: missing_p
  exit: 2
  needle: missing arrays
- damage: missing_names
  exit: 2
  needle: missing arrays
- damage: p_wrong_ndim
  exit: 2
  needle: trajectory.npz
- damage: p_two_columns
  exit: 2
  needle: trajectory.npz
- damage: v_shorter
  exit: 2
  needle: trajectory.npz
- damage: t_shorter
  exit: 2
  needle: trajectory.npz
- damage: slack_wrong_shape
  exit: 2
  needle: trajectory.npz
- damage: empty_record
  exit: 2
  needle: trajectory.npz
- damage: p_nan
  exit: 1
  needle: finite_state
- damage: v_inf
  exit: 1
  needle: finite_state
- damage: t_nan
  exit: 2
  needle: trajectory.npz
- damage: dt_zero
  exit: 2
  needle: trajectory.npz
- damage: dt_array
  exit: 2
  needle: trajectory.npz
- damage: record_every_zero
  exit: 2
  needle: record_every
- damage: leader_out_of_range
  exit: 2
  needle: leader
- damage: leader_negative
  exit: 2
  needle: leader
- damage: leader_other_agent
  exit: 2
  needle: leader
- damage: offsets_wrong_shape
  exit: 2
  needle: offsets
- damage: offsets_changed
  exit: 2
  needle: offsets
- damage: names_changed
  exit: 2
  needle: differ
- damage: agents_dropped
  exit: 2
  needle: agents
- damage: p_string_dtype
  exit: 2
  needle: trajectory.npz
- damage: scenario_not_yaml
  exit: 2
  needle: scenario.yaml
- damage: scenario_invalid
  exit: 2
  needle: scenario.yaml
- damage: scenario_alias_bomb
  exit: 2
  needle: scenario.yaml
- damage: scenario_mesh_outside
  exit: 2
  needle: scenario.yaml
- damage: teleport
  exit: 1
  needle: ''
- damage: speeding
  exit: 1
  needle: ''
- damage: through_obstacle
  exit: 1
  needle: ''
- damage: pair_collision
  exit: 1
  needle: ''
