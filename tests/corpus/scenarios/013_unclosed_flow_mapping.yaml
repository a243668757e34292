name: x
agents:
  - {name: a
