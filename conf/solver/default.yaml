n_beliefs: 256
n_alphas: 256
max_iter: 200
tol: 0.01
