#!/usr/bin/env bash
# solver_ub (issue 17, upper bound): the 1,024 perturbed user-study A-POMDPs in one jitted vmapped solve on one GPU,
# without the Freudenthal grid (--grid 0: sawtooth + FIB, the state before) and with it (--grid auto: M = 4,
# 1,365 points). Prints per run the markdown row of bench_solve.py: compile s, solve s (the wall time of the
# solve), lower/upper means, relative gap median / max, share within 1 %, iterations, peak device memory.
# Runs from the repo root: bash benchmarks/gpu/solver_ub.sh $OUT   (about 2-4 min; each run < 140 s)
set -uo pipefail
out=${1:-/tmp/bench_out}; mkdir -p "$out"
. benchmarks/gpu/env.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
for g in 0 auto; do
  echo "=== grid $g ($(date -u +%H:%M:%S))"
  timeout 140 python3 benchmarks/bench_solve.py --n 1024 --grid "$g" --pomdppy '' --out "$out/solve_1024_grid_$g.json" \
    2>&1 | grep -v "^WARNING" | tail -n 4
  echo "rc=${PIPESTATUS[0]}"
done
