#!/usr/bin/env bash
# solver_big (issue 17): RockSample(7,8) and (5,7) on one GPU from the sparse generator (no dense T),
# each by fabric-solve in a fresh process. Run from the repo root: bash benchmarks/gpu/solver_big.sh $OUT
# (about 3 min; 30 s solve each after its cold compile). Prints one markdown row per model (lower, upper, gap,
# iterations, compile s, wall s, peak RSS) and the solver's memory-estimate line; $OUT/gpu_solver_big.json the rows.
set -uo pipefail
out=${1:-/tmp/bench_out}; mkdir -p "$out"
. benchmarks/gpu/env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv
timeout 230 python3 benchmarks/bench_solve_scale.py --models rs78 rs57 --time-limit 30 --belief-points 256 \
  --memory-limit 16GB --out "$out/gpu_solver_big.json" 2>&1 | tail -n 12
