# @package _global_
# The paper's scale: K = 20 policies from N = 1024 candidates, 16 known types, 90 tasks per pair.
defaults:
  - override /sim: mjx
library:
  n_candidates: 1024
  n_eval_humans: 64
  k: 20
  # the 1,025 + 1 entries x 64 humans x 2 tasks (131k tasks) are evaluated on the event backend, its durations,
  # belt wait and placement rates calibrated in the stage from an MJX run of the base and reactive entries against
  # the same humans (256 MJX tasks); library.evaluation=sim evaluates all 131k in MJX (2.7 G executed physics steps)
  evaluation: event_mjx
  side_by_side: false
  calibration_one_round: true  # the calibration's 256 MJX tasks at once: 1 task's depth (64 decisions), not 2
sim:
  # MuJoCo's CG constraint solver: the same cube motion as Newton's within 1 mm (test_mjx_physics_model), without the
  # batched Cholesky that was ~38 % of a dependent physics step on the GPU
  physics_solver: CG
abps:
  n_tasks: 90
  # the grid's side-by-side rounds stop after 2 (the fixed point takes 3): 0.46 % of the tasks differ from the exact
  # run, every (policy, type) mean within 0.7 SE of it (BENCHMARKS.md, 2026-12-20); abps.mjx_rounds=0 runs it exactly
  mjx_rounds: 2
  # the closed-loop evaluation (each task's policy chosen from the last task's outcome: a session's 90 tasks one
  # after another, ~5.65 M dependent MJX steps) runs on the event backend in the world fitted to this grid's MJX logs
  # (abps_models/event_world.json); abps.evaluation=sim runs it in MJX
  evaluation: event_mjx
scenario:
  n_tasks: 90
  switch_every: 10
  n_seeds: 16
run_name: paper
fidelity:
  # the fidelity targets are the event backend's (its calibration); both studies in MJX are ~0.5 M dependent steps
  backend: event
solver:
  n_beliefs: 128
  n_alphas: 256
  upper: sawtooth  # as before; fib (the default run's choice, measured there) is unmeasured at this scale
