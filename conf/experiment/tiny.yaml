# @package _global_
# A tiny run for tests and notebooks' CI: seconds on a CPU.
library:
  n_candidates: 8
  n_eval_humans: 4
  k: 3
humans:
  n_unknown: 2
abps:
  n_tasks: 4
scenario:
  n_tasks: 6
  switch_every: 3
  n_seeds: 2
solver:
  n_beliefs: 64
  n_alphas: 64
  max_iter: 60
run_name: tiny
fidelity:
  simulation: false
  short_term_tasks: 2
  short_term_seeds: 2
