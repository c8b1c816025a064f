#!/usr/bin/env bash
# fid_sim (issue 14, simulation study): the calibration of the simulation study with the original's sampler humans
# (temperature 1.0) and the task-weighted, first-step-skipped histograms of true observables (fa624eb), then the fidelity benchmark at
# H200 size on the fitted world. Runs from the repo root: bash benchmarks/gpu/fid_sim.sh $OUT  (< 5 min).
# Prints: the calibration's best/base held-out TV, Spearman (calibrate: ... lines), then bench_fidelity's target
# table (tv_heldout, spearman, reactive_best_types, base_minus_random, type_separation) for the fitted world.
# Files: $OUT/cal/calibrate/{calibration.json,env_params.json,calibration.parquet}, $OUT/fidelity_sim_gpu.json
set -uo pipefail
out=${1:-/tmp/fid_sim_out}; mkdir -p "$out"
. benchmarks/gpu/env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/gpu.txt"
SECONDS=0
timeout 200 python3 -m pipelines.calibrate calibrate.n_samples=1024 calibrate.n_rounds=4 calibrate.shrink=0.6 \
  calibrate.n_tasks=50 calibrate.n_seeds=2 calibrate.final_tasks=200 calibrate.final_seeds=4 calibrate.chunk=256 \
  hydra.run.dir="$out/cal" > "$out/calibrate.log" 2>&1
echo "calibrate rc=$? ${SECONDS}s"; grep -E "round|calibrate:" "$out/calibrate.log" | tail -6
env_json="$out/cal/calibrate/env_params.json"
if [ -f "$env_json" ]; then  # the fit's shared fields plus its simulation-study fields (belt wait, timeout) in one file
  python3 - "$env_json" "$out/env_sim.json" <<'PY'
import json, sys
b = json.load(open(sys.argv[1])); p = b.get("params", {})
for k, v in b.get("settings", {}).get("simulation_study", {}).items():
    p.setdefault(k, {}).update(v) if isinstance(v, dict) else p.__setitem__(k, v)
b["params"] = p; json.dump(b, open(sys.argv[2], "w"))
PY
  env_json="$out/env_sim.json"
else
  env_json=calibrated
fi
timeout 90 python3 benchmarks/bench_fidelity.py --env "$env_json" --sim-tasks 200 --sim-seeds 4 --no-user \
  --out "$out/fidelity_sim_gpu.json" > "$out/bench.log" 2>&1
echo "bench rc=$? ${SECONDS}s"; tail -n 10 "$out/bench.log"
