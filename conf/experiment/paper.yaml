# @package _global_
# The paper's scale: K = 20 policies from N = 1024 candidates, 16 known types, 90 tasks per pair.
defaults:
  - override /sim: mjx
library:
  n_candidates: 1024
  n_eval_humans: 64
  k: 20
abps:
  n_tasks: 90
scenario:
  n_tasks: 90
  switch_every: 10
  n_seeds: 16
run_name: paper
solver:
  n_beliefs: 128
  n_alphas: 256
  upper: sawtooth  # as before; fib (the default run's choice, measured there) is unmeasured at this scale
