# Stage fidelity: ours vs the original (simulation study) and the user-study short-term table with paired tests;
# every issue-14 target marked met or not (fidelity/fidelity.json, fidelity.parquet).
simulation: true
sim_tasks: 50
sim_seeds: 2
max_steps: 24
short_term_tasks: 6
short_term_seeds: 4
env_params: null
backend: null  # event | mjx; null: sim.backend
