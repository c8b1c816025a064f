#!/usr/bin/env bash
# Every GPU benchmark in one go on a lent machine (part A or B fits one 10-minute call).
#   bash benchmarks/gpu_run.sh A|B|C|D|M|N OUT_DIR   (M: the MJX paper grid alone, bench_mjx_grid.py;
#   N: issue 19, the MJX paper grid with its rounds and device times, then the MJX paper pipeline's stages;
#   N2: the same grid with 5 physics steps of 0.02 s per tick, the depth lever, about 5 minutes;
#   N6: the grid with the CG constraint solver (SceneConfig.solver), at 10 x 0.01 s and 5 x 0.02 s substeps;
#   N7: the grid with XLA command buffers (CUDA graphs) over while-loops and conditionals, Newton and CG 5 x 0.02 s;
#   N8: bounded rounds (2) with CG at 10 x 0.01 s, then experiment=paper (N8_FULL=1: then 5 x 0.02 s, command buffers); N8b: that pipeline again on the same warm machine (caches filled);
#   N9: the grid at 2 rounds, CG, 5 x 0.02 s with the matched contact (sim.physics_contact=matched), compared with the
#   paper physics (10 x 0.01 s) on the same keys, then experiment=paper with that scene, per stage (< 9 min; N9_PLAIN=1:
#   also MuJoCo's contact at 5 x 0.02 s against the same reference, about 1 minute more);
#   N3: a jax.profiler trace of a short MJX rollout at 1,000 and 28,800 pairs, summarised, about 4 minutes;
#   N4: the paper library stage's candidate evaluation (1,026 entries x 64 humans x 2 tasks) on the event backend
#   calibrated from MJX, uncalibrated, and all in MJX: seconds, rounds, dependent steps, rank agreement, < 9 minutes;
#   N5: python -m pipelines.train experiment=paper end to end (library.evaluation=event_mjx) with per-stage seconds;
#   N5c: the same run continued on the same warm machine where N5's 500 s stopped it)
# Wheels missing on the machine (mujoco, mujoco-mjx, mcap, hydra) are installed from .whl/ when present.
# More GPU measurements, one script each (wheels from .whl/ as here): benchmarks/gpu/solver_ub.sh (1,024 A-POMDPs, gap
#   with and without the grid), solver_big.sh (RockSample(7,8)/(5,7)), fid_sim.sh (simulation-study calibration and
#   fidelity at H200 size), fid_user.sh (user-study table 16 x 32 x 10); each: bash benchmarks/gpu/<name>.sh OUT_DIR
set -uo pipefail
part=${1:-A}; out=${2:-/tmp/bench_out}; mkdir -p "$out"
. benchmarks/gpu/env.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
run() { local name=$1 limit=$2; shift 2; echo "=== $name ($(date -u +%H:%M:%S))"; timeout "$limit" "$@" > "$out/$name.log" 2>&1; echo "rc=$? $name"; tail -n 4 "$out/$name.log"; }
# a paper run's stages: their log lines, one JSON of every finished stage's record (at most 8 files come back from a
# lent machine) and the per-stage seconds with their sum. paper_stages NAME RUN_DIR (the log is $out/NAME.log)
paper_stages() { local name=$1 d=$2
  grep -E "stage .* (done in|reused)|candidates evaluated|Error|error" "$out/$name.log" | head -24
  python3 -c 'import glob, json, os, sys; json.dump({os.path.basename(os.path.dirname(f)): json.load(open(f))
    for f in sorted(glob.glob(sys.argv[2] + "/*/stage.json"))}, open(sys.argv[1], "w"), indent=1)' \
    "$out/${name}_stages.json" "$d"
  python3 -c 'import json, sys; d = json.load(open(sys.argv[1])); print({k: v.get("seconds") for k, v in d.items()},
    "sum", round(sum(v.get("seconds", 0) for v in d.values()), 1))' "$out/${name}_stages.json"
}
if [ "$part" = M ]; then  # the MJX paper grid, tasks side by side (about 3-4 minutes, compile included)
  run mjx_grid 290 python3 benchmarks/bench_mjx_grid.py --policies 20 --types 16 --tasks 90 --out "$out/mjx_grid.json"
elif [ "$part" = N ]; then  # issue 19 in one call (< 8 min): the MJX paper grid, then the MJX paper pipeline
  # (a) 20 x 16 x 90 side by side, one run (compiles apart): s, tasks/s, useful/executed, rounds (tasks run and
  #     settled), s per round and ms per dependent physics step (the device-side timer of each round)
  run mjx_grid 280 python3 benchmarks/bench_mjx_grid.py --policies 20 --types 16 --tasks 90 --no-warm \
    --out "$out/mjx_grid.json"
  grep -E "^rollout_pairs_parallel: round|MJX paper grid|decisions/task" "$out/mjx_grid.log"
  # (b) python -m pipelines.train experiment=paper (MJX) end to end, per-stage seconds (whatever finishes in 170 s)
  rm -rf /tmp/paper_run
  SECONDS=0
  run paper 170 python3 -m pipelines.train experiment=paper hydra.run.dir=/tmp/paper_run
  echo "paper pipeline wall s: $SECONDS (limit 170)"
  grep -E "stage .* done in|Error|error" "$out/paper.log" | head -20
  # one file for every finished stage's record (at most 8 files come back from a lent machine)
  python3 -c 'import glob, json, os, sys; json.dump({os.path.basename(os.path.dirname(f)): json.load(open(f))
    for f in sorted(glob.glob("/tmp/paper_run/*/stage.json"))}, open(sys.argv[1], "w"), indent=1)' "$out/paper_stages.json"
  python3 -c 'import json, sys; print({k: v.get("seconds") for k, v in json.load(open(sys.argv[1])).items()})' \
    "$out/paper_stages.json"
elif [ "$part" = N2 ]; then  # issue 19's depth lever, not the default physics: the same grid with 5 physics steps of
  # 0.02 s per 0.1 s tick instead of 10 of 0.01 s (half the dependent steps; outcomes agree only statistically)
  run mjx_grid_5x002 300 python3 benchmarks/bench_mjx_grid.py --policies 20 --types 16 --tasks 90 --no-warm \
    --substeps 5 --timestep 0.02 --out "$out/mjx_grid_5x002.json"
  grep -E "^rollout_pairs_parallel: round|MJX paper grid|decisions/task" "$out/mjx_grid_5x002.log"
elif [ "$part" = N6 ]; then  # issue 19's solver lever (about 3 minutes): the grid with MuJoCo's CG constraint
  # solver (no batched Cholesky: potrf + trsm were ~38 % of a dependent step at width 28,800 in N3's profile),
  # at the default 10 x 0.01 s substeps and at N2's 5 x 0.02 s
  run mjx_grid_cg 200 python3 benchmarks/bench_mjx_grid.py --policies 20 --types 16 --tasks 90 --no-warm \
    --solver CG --out "$out/mjx_grid_cg.json"
  grep -E "MJX paper grid|decisions/task" "$out/mjx_grid_cg.log"
  run mjx_grid_cg_5x002 200 python3 benchmarks/bench_mjx_grid.py --policies 20 --types 16 --tasks 90 --no-warm \
    --solver CG --substeps 5 --timestep 0.02 --out "$out/mjx_grid_cg_5x002.json"
  grep -E "MJX paper grid|decisions/task" "$out/mjx_grid_cg_5x002.log"
elif [ "$part" = N7 ]; then  # issue 19's launch lever (about 5 minutes): the grid with XLA's command buffers (CUDA
  # graphs) extended to while-loops and conditionals, so a dependent step's ~260 kernels launch as one graph
  cb="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1"
  XLA_FLAGS="$cb" timeout 60 python3 -c 'import jax, jax.numpy as jnp; print(jax.devices(), jax.jit(lambda x: jax.lax.fori_loop(0, 9, lambda i, y: y * 2 + 1, x))(jnp.ones(3)))' 2>&1 | tail -3
  XLA_FLAGS="$cb" run mjx_grid_cb 200 python3 benchmarks/bench_mjx_grid.py --policies 20 --types 16 --tasks 90 --no-warm \
    --out "$out/mjx_grid_cb.json"
  grep -E "^rollout_pairs_parallel: round|MJX paper grid|decisions/task" "$out/mjx_grid_cb.log"
  XLA_FLAGS="$cb" run mjx_grid_cb_cg_5x002 200 python3 benchmarks/bench_mjx_grid.py --policies 20 --types 16 --tasks 90 \
    --no-warm --solver CG --substeps 5 --timestep 0.02 --out "$out/mjx_grid_cb_cg_5x002.json"
  grep -E "^rollout_pairs_parallel: round|MJX paper grid|decisions/task" "$out/mjx_grid_cb_cg_5x002.log"
elif [ "$part" = N8 ] || [ "$part" = N8b ]; then  # issue 19 (< 9 min): bounded rounds (abps.mjx_rounds=2: 2 rounds
  # instead of 3, the models within sampling error of the fixed point) with CG at 10 x 0.01 s (the paper experiment's
  # physics); then experiment=paper, per stage; then (N8_FULL) 5 x 0.02 s and XLA command buffers on it. N8b: the
  # pipeline again in a new run directory on the same warm machine (compile caches filled by N8)
  cb="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1"
  if [ "$part" = N8 ]; then
    run mjx_grid_r2_cg 150 python3 benchmarks/bench_mjx_grid.py --policies 20 --types 16 --tasks 90 --no-warm \
      --max-rounds 2 --solver CG --out "$out/mjx_grid_r2_cg.json"
    grep -E "MJX paper grid|decisions/task" "$out/mjx_grid_r2_cg.log"
  fi
  d=/tmp/paper_$part; rm -rf "$d"
  SECONDS=0
  run "paper_$part" 270 python3 -m pipelines.train experiment=paper hydra.run.dir="$d" progress=false
  echo "paper pipeline wall s: $SECONDS (limit 270; goal 120 end to end)"
  paper_stages "paper_$part" "$d"
  if [ "$part" = N8 ] && [ -n "${N8_FULL:-}" ]; then
    run mjx_grid_r2_cg5 120 python3 benchmarks/bench_mjx_grid.py --policies 20 --types 16 --tasks 90 --no-warm \
      --max-rounds 2 --solver CG --substeps 5 --timestep 0.02 --out "$out/mjx_grid_r2_cg5.json"
    grep -E "MJX paper grid|decisions/task" "$out/mjx_grid_r2_cg5.log"
    XLA_FLAGS="$cb" run mjx_grid_r2_cg5_cb 120 python3 benchmarks/bench_mjx_grid.py --policies 20 --types 16 --tasks 90 \
      --no-warm --max-rounds 2 --solver CG --substeps 5 --timestep 0.02 --out "$out/mjx_grid_r2_cg5_cb.json"
    grep -E "MJX paper grid|decisions/task" "$out/mjx_grid_r2_cg5_cb.log"
  fi
elif [ "$part" = N9 ]; then  # issue 19 (< 9 min): the paper grid with 5 physics steps of 0.02 s per tick and the
  # contact scaled to them (SceneConfig.contact="matched": the 10 x 0.01 s scene's rest depth and response per unit
  # time), 2 rounds, CG; --compare-scene runs the paper physics (10 x 0.01 s, MuJoCo's contact) on the same keys and
  # compares the task outcomes per (policy, type) (paired z of utility, success, decisions); then experiment=paper
  # with that scene (sim.physics_substeps=5 sim.physics_contact=matched), per stage
  run mjx_grid_r2_cg5m 230 python3 benchmarks/bench_mjx_grid.py --policies 20 --types 16 --tasks 90 --no-warm \
    --max-rounds 2 --solver CG --substeps 5 --timestep 0.02 --contact matched --compare-scene \
    --out "$out/mjx_grid_r2_cg5m.json"
  grep -E "^rollout_pairs_parallel: round|MJX paper grid|decisions/task|reference scene" "$out/mjx_grid_r2_cg5m.log" | cut -c1-1500
  if [ -n "${N9_PLAIN:-}" ]; then  # the check's power: MuJoCo's contact at 5 x 0.02 s against the same reference
    run mjx_grid_r2_cg5 120 python3 benchmarks/bench_mjx_grid.py --policies 20 --types 16 --tasks 90 --no-warm \
      --max-rounds 2 --solver CG --substeps 5 --timestep 0.02 --compare-scene \
      --reference-tasks "$out/mjx_grid_r2_cg5m_tasks.npz" --out "$out/mjx_grid_r2_cg5.json"
    grep -E "MJX paper grid|reference scene" "$out/mjx_grid_r2_cg5.log" | cut -c1-1500
  fi
  d=/tmp/paper_N9; rm -rf "$d"
  SECONDS=0
  run paper_N9 270 python3 -m pipelines.train experiment=paper sim.physics_substeps=5 sim.physics_contact=matched \
    hydra.run.dir="$d" progress=false
  echo "paper pipeline wall s: $SECONDS (limit 270; goal 120 end to end)"
  paper_stages paper_N9 "$d"
elif [ "$part" = N3 ]; then  # issue 19's device profile (about 3-4 minutes): a traced 2-decision MJX rollout at 1,000
  # and 28,800 pairs side by side: ms, kernels and device busy fraction per dependent physics step, top kernels
  run mjx_profile 300 python3 benchmarks/bench_mjx_profile.py --widths 1000,28800 --decisions 2 \
    --trace-dir /tmp/mjx_traces --out "$out/mjx_profile.json"
  grep -E "^width|%" "$out/mjx_profile.log"
elif [ "$part" = N4 ]; then  # issue 19: the library stage at paper size (< 9 min): the calibrated event evaluation
  # first (the MJX calibration run of base + reactive, 256 tasks in one round, then 131k event tasks), the uncalibrated
  # event one, then all 131k tasks in MJX one after another (the stage before issue 19's change; side by side is not
  # run: on the CPU count it needs 2 full-width rounds, the same depth and twice the executed physics steps); per entry
  # the mean utilities' rank agreement and the pruned-set overlap of each event evaluation with MJX's
  run mjx_library 500 python3 benchmarks/bench_mjx_library.py --backend mjx --methods event_mjx,event,seq \
    --out "$out/mjx_library.json"
  grep -E "^entries|^event_mjx|^event|^seq" "$out/mjx_library.log" | cut -c1-700
elif [ "$part" = N5 ] || [ "$part" = N5c ]; then  # issue 19's headline: experiment=paper end to end on one GPU,
  # per stage (< 9 min a call). N5 starts afresh; N5c, on the same warm machine, continues the run where the last call
  # stopped (finished stages are reused from outputs/paper_gpu, which stays between calls; each stage's own seconds
  # are in its stage.json, so the stages of two calls add up to the end-to-end figure)
  d=outputs/paper_gpu
  [ "$part" = N5 ] && rm -rf "$d"
  SECONDS=0
  run "paper_$part" 500 python3 -m pipelines.train experiment=paper hydra.run.dir="$d" progress=false
  echo "paper pipeline wall s this call: $SECONDS (limit 500; goal 120 end to end)"
  paper_stages "paper_$part" "$d"
elif [ "$part" = D ]; then  # the shortest useful set (about 7 minutes)
  run solve 110 python3 benchmarks/bench_solve.py --n 1 64 1024 --pomdppy none --out "$out/solve.json"
  run physics 150 python3 benchmarks/bench_physics.py --batches 1000,8000,32000 --grid --grid-tasks 1 --out "$out/physics.json"
  run scale 90 python3 benchmarks/bench_scale.py --candidates 1024 --grid 20x16x90 200x16x90 --n-beliefs 64 --out "$out/scale.json"
  run fit 50 python3 benchmarks/bench_fit.py --n 10000 --repeat 1 --steps 50 --em-iterations 10 --out "$out/fit.json"
elif [ "$part" = C ]; then  # the essentials in one call
  run solve 120 python3 benchmarks/bench_solve.py --n 1 64 1024 --pomdppy none --out "$out/solve.json"
  run abps 130 python3 benchmarks/bench_abps.py --paper --candidates 32 --k 20 --train-tasks 90 --seeds 16 --no-within --out "$out/abps.json"
  run physics 200 python3 benchmarks/bench_physics.py --batches 1000,8000,32000 --grid --grid-tasks 2 --out "$out/physics.json"
  run fit 60 python3 benchmarks/bench_fit.py --n 10000 --repeat 1 --out "$out/fit.json"
elif [ "$part" = A ]; then
  run solve 170 python3 benchmarks/bench_solve.py --n 1 64 1024 --pomdppy none --out "$out/solve.json"
  run physics 330 python3 benchmarks/bench_physics.py --batches 1000,8000,32000 --grid --grid-tasks 3 --out "$out/physics.json"
  run fit 80 python3 benchmarks/bench_fit.py --n 10000 --repeat 2 --out "$out/fit.json"
else
  run abps 240 python3 benchmarks/bench_abps.py --paper --candidates 64 --k 20 --train-tasks 90 --seeds 16 --out "$out/abps.json"
  run scale 300 python3 benchmarks/bench_scale.py --repeat 1 --out "$out/scale.json"
fi
ls -la "$out"
