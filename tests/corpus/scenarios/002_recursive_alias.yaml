name: x
agents: &a [1, *a]
