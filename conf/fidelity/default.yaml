# Stage fidelity: ours vs the original (simulation study) and the user-study short-term table with paired tests;
# every issue-14 target marked met or not (fidelity/fidelity.json, fidelity.parquet).
simulation: true
# 200 x 4 packages per cell (the benchmark's size): our own sampling adds ~0.01 to the held-out TV at 50 x 2, and
# the study costs a few seconds more than that (its compile and the library's solve dominate)
sim_tasks: 200
sim_seeds: 4
max_steps: 24
short_term_tasks: 6
short_term_seeds: 4
env_params: null
backend: null  # event | mjx; null: sim.backend
