n_tasks: 30
performance: gaussian
obs_code: code6
smoothing: 1.0
hazard: 0.1
