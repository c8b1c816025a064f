defaults:
  - base_fit
# The human-type fit (fit_types: true) on the default run's own steps.parquet (16 humans,
# 1,920 sequences, about 60,000 steps) takes about a minute of CPU with these settings, half
# that once the compilation cache is warm (BENCHMARKS.md, benchmarks/bench_type_fit.py): a
# 3-point grid per trait (81 starts) and at most 20 Adam steps, each human stopping earlier
# once its log-likelihood gains less than 1e-3 nats per logged step in 5 steps.
# For a finer fit: fit.type_grid_points=4 fit.type_steps=60.
type_grid_points: 3
type_steps: 20
