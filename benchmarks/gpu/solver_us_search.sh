#!/usr/bin/env bash
# solver_us_search (issue 17): the user-study A-POMDP certified in one fabric-solve call on one GPU: the solve with
# the four-step delayed-state bound (on the GPU, SOLVE_SECONDS wall; H200 at 420 s, TF32 then: lower 139.188), then
# the best-first search of the belief tree below b0 (fabric_jax.solvers.tree_upper, host numpy on the machine's
# CPUs, NODES nodes or SEARCH_SECONDS wall): the JSON's "upper" is min(the solve's, the search's root) and
# "relative_gap" the certified gap (1 % at lower 139.188 needs upper <= 140.580; the 2-core CPU, 2026-12-20, with
# the CPU solve's vectors: 140.587 at 36k nodes / 141 CPU s, 140.565 at 143k / 566 s, 140.542 at 400k / 1,454 s).
# Also (2) the search alone on the same tables
# with that solve's policy file, its upper against its node budget (benchmarks/bench_upper_search.py).
#   bash benchmarks/gpu/solver_us_search.sh OUT_DIR [SOLVE_SECONDS] [NODES] [SEARCH_SECONDS]
#   (about 5 + SOLVE_SECONDS/60 + SEARCH_SECONDS/60 minutes at most)
set -uo pipefail
out=${1:-/tmp/bench_out}; mkdir -p "$out"; limit=${2:-300}; nodes=${3:-400000}; search=${4:-600}
. benchmarks/gpu/env.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
nproc; cat /proc/loadavg
python3 -c 'from fabric_jax.models import library, cassandra; cassandra.write_pomdp(library.base_apomdp("user_study"), "/tmp/us.pomdp")'
echo "=== fabric-solve + upper search ($(date -u +%H:%M:%S))"
timeout $((limit + search + 240)) python3 -m fabric_jax.solvers.cli /tmp/us.pomdp --upper-delay 4 --upper-lookahead 2 \
  --expansion trials --belief-points 256 --memory-limit 40GB --time-limit "$limit" --upper-search "$nodes" \
  --upper-search-time "$search" --out "$out/us_search_gpu.policy" \
  > "$out/us_search_gpu.json" 2> "$out/us_search_gpu.log"; echo "rc=$?"; grep -v "^WARNING" "$out/us_search_gpu.log" | tail -n 20
cat "$out/us_search_gpu.json"
echo "=== the search alone on the solve's policy ($(date -u +%H:%M:%S))"
[ -s "$out/us_search_gpu.policy" ] && timeout $((search + 300)) python3 benchmarks/bench_upper_search.py --delay 4 \
  --nodes "$nodes" --seconds "$search" --policy "$out/us_search_gpu.policy" --out "$out/bench_upper_search_gpu.json" \
  2>&1 | grep -v "^WARNING" | tail -n 16
ls -la "$out"
