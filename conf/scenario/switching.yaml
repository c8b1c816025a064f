n_tasks: 24
switch_every: 6
order: random
n_seeds: 4
