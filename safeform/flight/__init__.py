"""Flight: take a run folder to rigid-body models and to real drone stacks.

A layer between :mod:`safeform.analysis` and :mod:`safeform.present`: it reads run
folders and trajectories, exports them (:mod:`safeform.flight.export`) and audits what it
exports with :mod:`safeform.analysis.audit`. Its heavy optional packages (the ``flight``
extra: cflib, mcap, mcap-ros2-support) are imported inside the functions that use them,
so that ``import safeform`` never loads them.
"""
