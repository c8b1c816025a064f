n_beliefs: 64
n_alphas: 128
max_iter: 200
tol: 0.01
memory_limit: null  # bytes per solve call (a batch together); null: half the device memory
