n_beliefs: 64
n_alphas: 128
max_iter: 200
tol: 0.01
upper: fib  # fib | sawtooth: the policies are the lower bound's; on the default library fib gives the same ones at 1/3 the CPU
grid: 0  # with upper=sawtooth: a Freudenthal grid of this resolution beside it (0: off; tightens the upper bound only, ~4x the solve)
memory_limit: null  # bytes per solve call (a batch together); null: half the device memory
