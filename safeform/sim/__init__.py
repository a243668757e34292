"""The closed loop and what it records: the simulation, the trajectory contract, the run folder."""
