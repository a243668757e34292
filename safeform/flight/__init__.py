"""Flying a plan on a rigid-body quadrotor model (``safeform fly``).

The room between :mod:`safeform.analysis` and :mod:`safeform.present`: it reads run
folders and trajectories, flies them through rotorpy's multirotor model and SE(3)
controller (:mod:`safeform.flight.fly`) and audits what flew with :mod:`safeform.analysis`.
rotorpy is an optional dependency (``pip install -e '.[flight]'``); it is imported only
when a flight runs, so ``import safeform.flight`` stays light.
"""
