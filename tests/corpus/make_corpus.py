"""Write the malformed-scenario corpus (``tests/corpus/scenarios/``) and its manifest.

    python tests/corpus/make_corpus.py

Deterministic: the same files for the same shipped scenarios. Each case is a shipped
scenario with one defect (issue 12's cases among them), made on the text or on the parsed
mapping; ``manifest.yaml`` gives, per file, the exit code ``safeform validate`` must give
(always 2) and the field (or ``line N, column M`` where there is no field) its one-line
message must name. The test (``tests/test_corpus.py``) checks the files against the
manifest, and that this script would write exactly the committed files.

Damaged run folders are not committed: ``RUN_DAMAGES`` (here, so the manifest and the
damage live together) are applied by the test to copies of one real short run.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any, Callable

import yaml

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
SCEN = ROOT / "scenarios"
ELEVEN = (SCEN / "eleven_spheres.yaml").read_text(encoding="utf-8")
SWAP = (SCEN / "head_on_swap.yaml").read_text(encoding="utf-8")
MESH = (SCEN / "mesh_obstacle.yaml").read_text(encoding="utf-8")
DATA = yaml.safe_load(ELEVEN)


def text(old: str, new: str, base: str = ELEVEN) -> Callable[[], str]:
    def make() -> str:
        assert base.count(old) == 1, f"{old!r} is not unique"
        return base.replace(old, new)

    return make


def edit(fn: Callable[[dict], None], base: dict | None = None) -> Callable[[], str]:
    def make() -> str:
        d = copy.deepcopy(DATA if base is None else base)
        fn(d)
        return yaml.safe_dump(d, sort_keys=False)

    return make


def put(path: str, value: Any) -> Callable[[dict], None]:
    def fn(d: dict) -> None:
        *head, last = path.split(".")
        node: Any = d
        for part in head:
            node = node[int(part)] if part.isdigit() else node[part]
        node[int(last) if last.isdigit() else last] = value

    return fn


def drop(path: str) -> Callable[[dict], None]:
    def fn(d: dict) -> None:
        *head, last = path.split(".")
        node: Any = d
        for part in head:
            node = node[int(part)] if part.isdigit() else node[part]
        del node[int(last) if last.isdigit() else last]

    return fn


def raw(s: str) -> Callable[[], str]:
    return lambda: s


def alias_bomb() -> str:
    lines = ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    prev = "a"
    for c in "bcdefghi":
        lines.append(f"{c}: &{c} [" + ", ".join([f"*{prev}"] * 9) + "]")
        prev = c
    return "\n".join(lines) + "\n"


def alias_bomb_in_a_field() -> str:
    """The bomb inside a real scenario (in ``description``), so a naive loader validates it."""
    bomb = alias_bomb().replace("\n", "\n  ")
    return ELEVEN.replace("name: eleven_spheres\n", "name: eleven_spheres\nx-anchors:\n  " + bomb + "\n", 1)


# (file stem, maker, field that must be named, extra needles)
CASES: list[tuple[str, Callable[[], str], str, list[str]]] = [
    # ---- YAML level: line:column where there is no field
    ("alias_bomb", alias_bomb, "line 6, column", ["alias"]),
    ("alias_bomb_in_scenario", alias_bomb_in_a_field, "line", ["alias"]),
    ("recursive_alias", raw("name: x\nagents: &a [1, *a]\n"), "line 2, column", ["recursive"]),
    ("undefined_alias", raw("name: x\nagents: *nope\n"), "line 2, column", ["alias"]),
    ("deep_flow_list_100000", raw("name: x\nagents: " + "[" * 100_000 + "]" * 100_000 + "\n"), "line 2, column", ["nest"]),
    ("deep_block_list_200", raw("name: x\nagents:\n" + "".join("  " * i + "-\n" for i in range(1, 200)) + "  " * 200 + "- 1\n"),
     "line", ["nest"]),
    ("deep_mapping_100", raw("name: x\n" + "".join("  " * i + f"k{i}:\n" for i in range(100)) + "  " * 100 + "v: 1\n"),
     "line", ["nest"]),
    ("python_object_tag", raw("name: !!python/object/apply:os.system ['echo pwned']\n"), "line 1, column", ["tag"]),
    ("python_name_tag", text("name: eleven_spheres", "name: !!python/name:os.system"), "line", ["tag"]),
    ("custom_tag", text("goal: [20, 20, 10]", "goal: !vec [20, 20, 10]"), "line", ["tag"]),
    ("two_documents", raw(ELEVEN + "\n---\nname: second\n"), "line", ["document"]),
    ("tab_indentation", text("  v_max: [3, 3, 3]", "\tv_max: [3, 3, 3]"), "line", ["not valid YAML"]),
    ("bad_indentation", text("  a_max: [1, 1, 1]", "   a_max: [1, 1, 1]"), "line", ["not valid YAML"]),
    ("unclosed_flow_mapping", raw("name: x\nagents:\n  - {name: a\n"), "line", ["not valid YAML"]),
    ("unclosed_quote", text("name: eleven_spheres", 'name: "eleven_spheres'), "line", ["not valid YAML"]),
    ("duplicate_top_key", raw(ELEVEN + "\ngoal: [1, 2, 3]\n"), "line", ["twice"]),
    ("duplicate_nested_key", text("  R_S: 0.25 ", "  R_S: 0.25\n  R_S: 0.3 "), "line", ["twice"]),
    ("list_as_key", raw("[a, b]: 1\n"), "line 1, column", ["key"]),
    ("mapping_as_key", raw("{a: 1}: 1\n"), "line 1, column", ["key"]),
    ("bad_merge", raw("base: &b [1, 2]\nname: {<<: *b}\n"), "line", ["merge"]),
    # ---- not a scenario mapping
    ("empty_file", raw(""), "", ["empty"]),
    ("only_comments", raw("# nothing here\n"), "", ["empty"]),
    ("scalar_document", raw("just a string\n"), "", ["mapping"]),
    ("list_document", raw("- name: eleven_spheres\n- agents: []\n"), "", ["mapping"]),
    ("null_bytes", raw("name: x\x00\n"), "", ["YAML"]),
    # ---- numbers that are not numbers (strict floats, bools)
    ("dt_true", text("  dt: 0.001 ", "  dt: true "), "simulation.dt", []),
    ("t_max_yes", text("  t_max: 25 ", "  t_max: yes "), "simulation.t_max", []),
    ("gamma_string", text("  gamma: 4", "  gamma: fast"), "planner.gamma", ["fast"]),
    ("gamma_quoted_number", text("  gamma: 4", '  gamma: "4"'), "planner.gamma", []),
    ("seed_true", text("  seed: 0", "  seed: true"), "planner.seed", []),
    ("seed_float", text("  seed: 0", "  seed: 1.5"), "planner.seed", []),
    ("record_every_float", text("  stop_at_arrival: true ", "  record_every: 2.0\n  stop_at_arrival: true "),
     "simulation.record_every", []),
    ("segmentation_string", text("  segmentation: true", '  segmentation: "true"'), "planner.segmentation", []),
    ("segmentation_number", text("  segmentation: true", "  segmentation: 1"), "planner.segmentation", []),
    ("v_max_bool_component", text("  v_max: [3, 3, 3]", "  v_max: [3, true, 3]"), "limits.v_max[1]", []),
    ("goal_string_component", text("goal: [20, 20, 10]", "goal: [20, '20', 10]"), "goal[1]", []),
    ("claim_about_bool", edit(put("paper_claims.0.about", True)), "paper_claims[0].about", []),
    ("max_obstacle_rows_bool", edit(put("filter.max_obstacle_rows", True)), "filter.max_obstacle_rows", []),
    # ---- values validate accepted and plan then died on
    ("seed_negative", text("  seed: 0", "  seed: -1"), "planner.seed", []),
    ("seed_huge", text("  seed: 0", "  seed: 100000000000000000000000000000"), "planner.seed", []),
    ("max_iter_1e12", edit(put("filter.max_iter", 1e12)), "filter.max_iter", []),
    ("max_iter_int_1e12", edit(put("filter.max_iter", 10**12)), "filter.max_iter", []),
    ("t_max_1e9_steps", text("  t_max: 25 ", "  t_max: 1000000 "), "simulation.t_max", ["record_every", "GiB"]),
    ("t_max_1e9_steps_dt", text("  dt: 0.001 ", "  dt: 0.000000025 "), "simulation.t_max", ["record_every"]),
    ("t_max_1e300", text("  t_max: 25 ", "  t_max: 1e300 "), "simulation.t_max", []),
    ("t_max_1e400", text("  t_max: 25 ", "  t_max: 1e400 "), "simulation.t_max", []),
    ("goal_1e308", text("goal: [20, 20, 10]", "goal: [1e308, 20, 10]"), "goal[0]", []),
    ("goal_negative_1e308", text("goal: [20, 20, 10]", "goal: [20, -1e308, 10]"), "goal[1]", []),
    ("v_max_1e308", text("  v_max: [3, 3, 3]", "  v_max: [1e308, 3, 3]"), "limits.v_max[0]", []),
    ("a_max_1e308", text("  a_max: [1, 1, 1]", "  a_max: [1, 1, 1e308]"), "limits.a_max[2]", []),
    ("initial_position_1e308", text("initial_position: [1, 2, 1],", "initial_position: [1e308, 2, 1],"),
     "agents[0].initial_position[0]", []),
    ("offset_1e300", text("offset: [-2, 0, 0]}", "offset: [-2, 1e300, 0]}"), "agents[0].offset[1]", []),
    ("radius_1e308", text("center: [6, 8, 3],   radius: 0.25", "center: [6, 8, 3],   radius: 1e308"),
     "obstacles[0].radius", []),
    ("k_att_1e308", text("  k_att: 2", "  k_att: 1e308"), "planner.k_att", []),
    ("hold_after_arrival_1e300", text("  stop_at_arrival: true ", "  hold_after_arrival: 1e300\n  stop_at_arrival: true "),
     "simulation.hold_after_arrival", []),
    ("R_C_1e308", text("  R_C: 3.5 ", "  R_C: 1e308 "), "limits.R_C", []),
    ("tau_huge_unchecked", lambda: ELEVEN.replace("  seed: 0", "  seed: 0\n  check_delay_bound: false")
     .replace("  tau: 0.01 ", "  tau: 100000000 "), "planner.tau", []),
    # ---- the schema (one defect each)
    ("nan_value", text("  v_max: [3, 3, 3]", "  v_max: [.nan, 3, 3]"), "limits.v_max[0]", ["finite"]),
    ("infinity", text("  k_att: 2", "  k_att: .inf"), "planner.k_att", []),
    ("negative_v_max", text("  v_max: [3, 3, 3]", "  v_max: [3, -3, 3]"), "limits.v_max[1]", []),
    ("zero_a_max", text("  a_max: [1, 1, 1]", "  a_max: [1, 1, 0]"), "limits.a_max[2]", []),
    ("vector_too_long", text("initial_position: [1, 1, 0.7]", "initial_position: [1, 1, 0.7, 2]"),
     "agents[1].initial_position", []),
    ("vector_too_short", text("initial_position: [1, 1, 0.7]", "initial_position: [1, 1]"), "agents[1].initial_position", []),
    ("vector_is_mapping", edit(put("goal", {"x": 1})), "goal", []),
    ("string_for_vector", edit(put("limits.v_max", "fast")), "limits.v_max", []),
    ("unknown_top_level_key", edit(put("colour", "red")), "colour", ["unknown key"]),
    ("unknown_nested_key", edit(put("limits.range_pair", "all")), "limits.range_pair", ["unknown key"]),
    ("typo_in_key", text("  v_max: [3, 3, 3]", "  v_maxx: [3, 3, 3]"), "limits.v_maxx", []),
    ("missing_goal", edit(drop("goal")), "goal", ["missing"]),
    ("missing_limits", edit(drop("limits")), "limits", ["missing"]),
    ("missing_planner", edit(drop("planner")), "planner", ["missing"]),
    ("missing_simulation", edit(drop("simulation")), "simulation", ["missing"]),
    ("missing_topology", edit(drop("topology")), "topology", ["missing"]),
    ("missing_alpha", edit(drop("planner.alpha")), "planner.alpha", ["missing"]),
    ("missing_dt", edit(drop("simulation.dt")), "simulation.dt", ["missing"]),
    ("agents_empty", edit(put("agents", [])), "agents", []),
    ("agents_not_list", edit(put("agents", "L")), "agents", []),
    ("agent_name_space", edit(put("agents.0.name", "F 1")), "agents[0].name", []),
    ("agent_name_too_long", edit(put("agents.0.name", "F" * 40)), "agents[0].name", []),
    ("agent_name_empty", edit(put("agents.0.name", "")), "agents[0].name", []),
    ("agent_role_captain", edit(put("agents.0.role", "captain")), "agents[0].role", []),
    ("scenario_name_slash", edit(put("name", "../../etc")), "name", []),
    ("scenario_name_empty", edit(put("name", "")), "name", []),
    ("description_number", edit(put("description", 42)), "description", []),
    ("edge_three_names", edit(put("topology.edges.0", ["F1", "F2", "F3"])), "topology.edges[0]", []),
    ("edges_not_list", edit(put("topology.edges", "all")), "topology.edges", []),
    ("range_pairs_some", edit(put("limits.range_pairs", "some")), "limits.range_pairs", []),
    ("R_S_negative", text("  R_S: 0.25 ", "  R_S: -0.25 "), "limits.R_S", []),
    ("R_C_zero", text("  R_C: 3.5 ", "  R_C: 0 "), "limits.R_C", []),
    ("alpha_one", text("  alpha: 0.5", "  alpha: 1.0"), "planner.alpha", []),
    ("alpha_zero", text("  alpha: 0.5", "  alpha: 0"), "planner.alpha", []),
    ("gamma_zero", text("  gamma: 4", "  gamma: 0"), "planner.gamma", []),
    ("tau_negative", text("  tau: 0.01 ", "  tau: -0.01 "), "planner.tau", []),
    ("tau_string", text("  tau: 0.01 ", "  tau: soon "), "planner.tau", []),
    ("d0_zero", text("  d0: 2 ", "  d0: 0 "), "planner.d0", []),
    ("lambda_negative", text("  lambda: 0.05 ", "  lambda: -0.05 "), "planner.lambda", []),
    ("subgoal_tolerance_zero", text("  subgoal_tolerance: 0.5 ", "  subgoal_tolerance: 0 "), "planner.subgoal_tolerance", []),
    ("protocol_7", text("  protocol: 26", "  protocol: 7"), "planner.protocol", []),
    ("planner_kind_rrt", text("  kind: paper", "  kind: rrt"), "planner.kind", []),
    ("apf_magic", text("  apf: improved", "  apf: magic"), "planner.apf", []),
    ("mpc_horizon_1", edit(put("planner.mpc", {"horizon": 1})), "planner.mpc.horizon", []),
    ("mpc_solver_cplex", edit(put("planner.mpc", {"solver": "cplex"})), "planner.mpc.solver", []),
    ("mpc_step_zero", edit(put("planner.mpc", {"step": 0})), "planner.mpc.step", []),
    ("dt_zero", text("  dt: 0.001 ", "  dt: 0 "), "simulation.dt", []),
    ("dt_negative", text("  dt: 0.001 ", "  dt: -0.001 "), "simulation.dt", []),
    ("t_max_negative", text("  t_max: 25 ", "  t_max: -25 "), "simulation.t_max", []),
    ("t_max_below_dt", text("  t_max: 25 ", "  t_max: 0.0001 "), "simulation.t_max", []),
    ("record_every_zero", edit(put("simulation.record_every", 0)), "simulation.record_every", []),
    ("goal_tolerance_zero", edit(put("simulation.goal_tolerance", 0)), "simulation.goal_tolerance", []),
    ("hold_negative", edit(put("simulation.hold_after_arrival", -1)), "simulation.hold_after_arrival", []),
    ("filter_kind_magic", text("  kind: qp ", "  kind: magic "), "filter.kind", []),
    ("clamp_reading_loose", edit(put("filter.clamp_reading", "loose")), "filter.clamp_reading", []),
    ("kappa_zero", edit(put("filter.kappa", 0)), "filter.kappa", []),
    ("kappa_two", edit(put("filter.kappa", 2)), "filter.kappa", []),
    ("eps_one", edit(put("filter.eps", 1.0)), "filter.eps", []),
    ("max_obstacle_rows_zero", edit(put("filter.max_obstacle_rows", 0)), "filter.max_obstacle_rows", []),
    ("max_obstacle_rows_100", edit(put("filter.max_obstacle_rows", 100)), "filter.max_obstacle_rows", []),
    ("max_iter_five", edit(put("filter.max_iter", 5)), "filter.max_iter", []),
    ("braking_fraction_zero", edit(put("filter.braking_fraction", 0)), "filter.braking_fraction", []),
    ("obstacle_type_cone", edit(put("obstacles.0", {"type": "cone", "center": [6, 8, 3]})), "obstacles[0]", ["cone"]),
    ("obstacle_without_type", text("{type: sphere, center: [6, 8, 3],", "{center: [6, 8, 3],"), "obstacles[0]", []),
    ("sphere_radius_zero", text("center: [6, 8, 3],   radius: 0.25", "center: [6, 8, 3],   radius: 0"), "obstacles[0].radius", []),
    ("sphere_radius_negative", text("center: [6, 8, 3],   radius: 0.25", "center: [6, 8, 3],   radius: -0.25"),
     "obstacles[0].radius", []),
    ("box_size_negative", edit(put("obstacles.0", {"type": "box", "center": [6, 8, 3], "size": [1, -1, 1]})),
     "obstacles[0].size[1]", []),
    ("box_rpy_two", edit(put("obstacles.0", {"type": "box", "center": [6, 8, 3], "size": [1, 1, 1], "rpy": [0, 0]})),
     "obstacles[0].rpy", []),
    ("cylinder_height_zero", edit(put("obstacles.0", {"type": "cylinder", "center": [6, 8, 3], "radius": 0.2, "height": 0})),
     "obstacles[0].height", []),
    ("obstacles_not_list", edit(put("obstacles", {"type": "sphere"})), "obstacles", []),
    ("claim_two_tests", edit(put("paper_claims.0.above", 1.0)), "paper_claims[0]", ["exactly one"]),
    ("claim_unknown_quantity", edit(put("paper_claims.0.quantity", "happiness")), "paper_claims[0].quantity", []),
    ("claim_rel_tol_zero", edit(put("paper_claims.0.rel_tol", 0)), "paper_claims[0].rel_tol", []),
    ("claim_source_empty", edit(put("paper_claims.0.source", "")), "paper_claims[0].source", []),
    # ---- semantic checks
    ("two_leaders", edit(put("agents.0.role", "leader")), "agents", ["leader"]),
    ("no_leader", edit(put("agents.3.role", "follower")), "agents", ["leader"]),
    ("leader_offset_not_zero", text("offset: [0, 0, 0]", "offset: [0, 0, 1]"), "agents[3].offset", []),
    ("duplicate_agent_name", edit(put("agents.1.name", "F1")), "agents[1].name", ["unique"]),
    ("edge_unknown_agent", edit(lambda d: d["topology"]["edges"].append(["F1", "F9"])), "topology.edges[5]", ["F9"]),
    ("self_loop", edit(lambda d: d["topology"]["edges"].append(["F2", "F2"])), "topology.edges[5]", ["self-loop"]),
    ("duplicate_edge", edit(lambda d: d["topology"]["edges"].append(["L", "F1"])), "topology.edges[5]", ["twice"]),
    ("disconnected", edit(put("topology.edges", [["F1", "L"], ["F2", "L"]])), "topology.edges", ["connected"]),
    ("tau_past_bound", text("  tau: 0.01 ", "  tau: 0.4 "), "planner.tau", ["stability bound"]),
    ("tau_not_multiple_of_dt", text("  tau: 0.01 ", "  tau: 0.0105 "), "planner.tau", ["dt"]),
    ("agent_inside_obstacle", edit(put("agents.1.initial_position", [6, 8, 3.1])), "agents[1].initial_position", []),
    ("offsets_too_close", edit(put("agents.1.offset", [-2, 0.3, 0])), "agents[1].offset", ["2 R_S"]),
    ("formation_exceeds_R_C", edit(put("agents.0.offset", [-3.5, 0, 0])), "agents[2].offset", ["R_C"]),
    ("agents_start_too_close", edit(put("agents.1.initial_position", [1, 1.8, 1])), "agents[1].initial_position", []),
    ("agents_start_beyond_R_C", edit(put("agents.0.initial_position", [1, 9, 1])), "agents[1].initial_position", ["R_C"]),
    ("R_C_not_above_2_R_S", text("  R_C: 3.5 ", "  R_C: 0.5 "), "limits.R_C", ["2 R_S"]),
    ("goal_inside_obstacle", edit(put("goal", [12, 13, 7.2])), "goal", ["obstacles[8]"]),
    ("two_agents_head_on_same_start", text("initial_position: [0, 0, 0]", "initial_position: [2.0, 0.2, 0.0]", SWAP),
     "agents[1].initial_position", []),
    # ---- security: mesh files outside the scenario's folder
    ("mesh_parent_path", text("file: meshes/torus.stl", "file: ../../../scenarios/meshes/torus.stl", MESH),
     "obstacles[0].file", ["outside", "--allow-outside-meshes"]),
    ("mesh_absolute_path", text("file: meshes/torus.stl", "file: /etc/ssh/ssh_host_key.stl", MESH),
     "obstacles[0].file", ["outside"]),
    ("mesh_home_path", text("file: meshes/torus.stl", "file: ~/secret.obj", MESH), "obstacles[0].file", ["outside"]),
    ("mesh_missing_file", text("file: meshes/torus.stl", "file: no_such_mesh.stl", MESH), "obstacles[0].file", []),
]


#: Damaged run folders: (name, damage, expected exit code, needle in the message). The
#: damage is a function name in tests/test_corpus.py's DAMAGES, applied to a copy of a
#: real short run; 2 = the folder cannot be judged, 1 = it can, and a limit was broken.
RUN_DAMAGES = [
    ("no_folder", 2, "no such run folder"),
    ("folder_is_file", 2, "not a folder"),
    ("no_trajectory", 2, "trajectory.npz"),
    ("no_scenario", 2, "scenario.yaml"),
    ("trajectory_is_folder", 2, "trajectory.npz"),
    ("trajectory_empty_file", 2, "trajectory.npz"),
    ("trajectory_random_bytes", 2, "not an npz"),
    ("trajectory_pickle", 2, "trajectory.npz"),
    ("trajectory_truncated", 2, "trajectory.npz"),
    ("trajectory_flipped_bytes", 2, "trajectory.npz"),
    ("trajectory_zip_of_text", 2, "trajectory.npz"),
    ("trajectory_object_array", 2, "trajectory.npz"),
    ("missing_p", 2, "missing arrays"),
    ("missing_names", 2, "missing arrays"),
    ("p_wrong_ndim", 2, "trajectory.npz"),
    ("p_two_columns", 2, "trajectory.npz"),
    ("v_shorter", 2, "trajectory.npz"),
    ("t_shorter", 2, "trajectory.npz"),
    ("slack_wrong_shape", 2, "trajectory.npz"),
    ("empty_record", 2, "trajectory.npz"),
    ("p_nan", 1, "finite_state"),  # a diverged record is a violation (exit 1), not bad input
    ("v_inf", 1, "finite_state"),
    ("t_nan", 2, "trajectory.npz"),
    ("dt_zero", 2, "trajectory.npz"),
    ("dt_array", 2, "trajectory.npz"),
    ("record_every_zero", 2, "record_every"),
    ("leader_out_of_range", 2, "leader"),
    ("leader_negative", 2, "leader"),
    ("leader_other_agent", 2, "leader"),
    ("offsets_wrong_shape", 2, "offsets"),
    ("offsets_changed", 2, "offsets"),
    ("names_changed", 2, "differ"),
    ("agents_dropped", 2, "agents"),
    ("p_string_dtype", 2, "trajectory.npz"),
    ("scenario_not_yaml", 2, "scenario.yaml"),
    ("scenario_invalid", 2, "scenario.yaml"),
    ("scenario_alias_bomb", 2, "scenario.yaml"),
    ("scenario_mesh_outside", 2, "scenario.yaml"),
    ("teleport", 1, ""),
    ("speeding", 1, ""),
    ("through_obstacle", 1, ""),
    ("pair_collision", 1, ""),
]


def build() -> dict[str, str]:
    """Every corpus file's name and text, and ``manifest.yaml``."""
    files: dict[str, str] = {}
    manifest = []
    for k, (stem, make, field, needles) in enumerate(CASES):
        name = f"{k:03d}_{stem}.yaml"
        files[name] = make()
        manifest.append({"file": name, "exit": 2, "field": field, "needles": needles})
    names = [c[0] for c in CASES]
    assert len(set(names)) == len(names), "case names must be unique"
    assert len(set(files.values())) == len(files), "two cases give the same file"
    head = ("# The malformed-scenario corpus: per file, the exit code of 'safeform validate' and the\n"
            "# field (or line, column) its one-line message names. Written by make_corpus.py.\n")
    files["manifest.yaml"] = head + yaml.safe_dump({"scenarios": manifest,
                                                    "runs": [{"damage": d, "exit": e, "needle": n}
                                                             for d, e, n in RUN_DAMAGES]},
                                                   sort_keys=False, width=120)
    return files


def main() -> None:
    out = HERE / "scenarios"
    out.mkdir(exist_ok=True)
    files = build()
    for old in out.glob("*.yaml"):
        if old.name not in files:
            old.unlink()
    for name, body in files.items():
        target = HERE / name if name == "manifest.yaml" else out / name
        target.write_bytes(body.encode("utf-8"))
    print(json.dumps({"scenarios": len(files) - 1, "runs": len(RUN_DAMAGES)}))


if __name__ == "__main__":
    main()
