n_candidates: 64
concentration: 50.0
n_eval_humans: 16
eval_tasks: 2
prune_fraction: 0.25
k: 8
cluster: kmedoids
