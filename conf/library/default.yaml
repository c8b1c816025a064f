n_candidates: 64
concentration: 50.0
n_eval_humans: 16
eval_tasks: 2
prune_fraction: 0.25
k: 8
cluster: kmedoids
# the reactive entry: triggers (time without a placement, not detected, a failed subtask), or observation_agent
# (the original simulator's reactive robot: fabric_jax.sim.controllers), and its time limit in s
reactive_rules: triggers
reactive_time_limit: 8.0
# how the candidates are evaluated: sim (the run's sim.backend), event (the event backend), event_mjx (the event
# backend with durations, belt wait and placement rates calibrated from an MJX run of the base and reactive entries
# against the same humans and tasks); side_by_side: a pair's tasks side by side (the same utilities, fewer rounds)
evaluation: sim
side_by_side: false
calibration_one_round: false  # event_mjx: the calibration's MJX tasks all at once (later ones from a guessed history)
