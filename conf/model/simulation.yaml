name: simulation
path: null
