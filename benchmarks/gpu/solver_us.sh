#!/usr/bin/env bash
# solver_us (issue 17): the user-study A-POMDP's certified gap on one GPU at the solver's full-float32 products
# (pbvi.exact_matmuls): (1) the delayed-state tables k = 1..4 at b0 (CPU: 161.52 / 147.831 / 142.749 / 140.696;
# a GPU figure above the CPU's means the products are not exact), (2) fabric-solve with the four-step bound and a
# depth-2 lookahead (CPU 2,400 s: lower 139.168, upper 140.659), (3) the 1,024 perturbed copies (solver_ub.sh's
# grid-0 row: what full float32 costs the batch; TF32 before: 2.5 s).
#   bash benchmarks/gpu/solver_us.sh OUT_DIR [SOLVE_SECONDS]   (about 3 + SOLVE_SECONDS/60 + 2 minutes)
set -uo pipefail
out=${1:-/tmp/bench_out}; mkdir -p "$out"; limit=${2:-240}
. benchmarks/gpu/env.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c 'from fabric_jax.models import library, cassandra; cassandra.write_pomdp(library.base_apomdp("user_study"), "/tmp/us.pomdp")'
echo "=== delayed tables ($(date -u +%H:%M:%S))"
timeout 200 python3 benchmarks/bench_delayed_bound.py --k 1 2 3 4 --tol 1e-5 --lower 139.168 \
  --out "$out/delayed_bound_gpu.json" 2>&1 | grep -v "^WARNING" | tail -n 8
echo "=== fabric-solve ($(date -u +%H:%M:%S))"
timeout $((limit + 150)) python3 -m fabric_jax.solvers.cli /tmp/us.pomdp --upper-delay 4 --upper-lookahead 2 \
  --expansion trials --belief-points 256 --memory-limit 40GB --time-limit "$limit" --out /tmp/us.policy \
  > "$out/us_solve_gpu.json" 2> "$out/us_solve_gpu.log"; echo "rc=$?"; tail -n 4 "$out/us_solve_gpu.log"; cat "$out/us_solve_gpu.json"
echo "=== 1,024 copies ($(date -u +%H:%M:%S))"
timeout 140 python3 benchmarks/bench_solve.py --n 1024 --grid 0 --pomdppy '' --out "$out/solve_1024_grid_0.json" \
  2>&1 | grep -v "^WARNING" | tail -n 4
ls -la "$out"
