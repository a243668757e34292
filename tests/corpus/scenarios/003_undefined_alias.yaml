name: x
agents: *nope
