"""Flight: take a run folder to a rigid-body quadrotor model and to real drone stacks.

The room between :mod:`safeform.analysis` and :mod:`safeform.present`: it reads run
folders and trajectories, flies them through rotorpy's multirotor model and SE(3)
controller (:mod:`safeform.flight.fly`, ``safeform fly``), exports them to flight-stack
files (:mod:`safeform.flight.export`, ``safeform export``), and audits what flew or was
exported with :mod:`safeform.analysis`. Its optional packages (the ``flight`` extra:
rotorpy, cflib, mcap, mcap-ros2-support) are imported only inside the functions that use
them, so ``import safeform.flight`` stays light.
"""
