#!/usr/bin/env bash
# fid_user (issue 14, USER STUDY short-term table), commits d401bb2 + 6d6226c and later: the user-study targets at a
# larger size on one GPU (event backend, calibrated world, 16 known types x 32 seeds x 10 tasks, common random
# numbers), three runs: (1) after (a give-up leaves the cube to the robot, max 64 steps per task), (2) the same with
# 128 steps per task (no truncation), (3) before (--give-up-fails: the old rule). Each prints the target table
# (task_success_proactive_ge_reactive ... takeovers_ge_95pct_ok: value, met) and short_term_s.
# Runs from the repo root: bash benchmarks/gpu/fid_user.sh $OUT   (about 2-3 min).
# Files: $OUT/fidelity_user_gpu_{after,after128,before}.json (means per controller, paired tests, targets).
set -uo pipefail
out=${1:-/tmp/fid_user_out}; mkdir -p "$out"
. benchmarks/gpu/env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/gpu.txt"
SECONDS=0
for cfg in "after:--short-max-steps 64" "after128:--short-max-steps 128" "before:--short-max-steps 64 --give-up-fails"; do
  name=${cfg%%:*}; args=${cfg#*:}
  timeout 80 python3 benchmarks/bench_fidelity.py --no-sim --short-tasks 10 --short-seeds 32 $args \
    --out "$out/fidelity_user_gpu_$name.json" > "$out/bench_$name.log" 2>&1
  echo "=== $name rc=$? ${SECONDS}s"; tail -n 10 "$out/bench_$name.log"
done
