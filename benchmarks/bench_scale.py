"""Scale-out throughput: candidate solving and the (policy × type × task) grid, on N devices.

    python benchmarks/bench_scale.py [--devices N] [--candidates 1024 10240] [--grid 20x16x90 20x160x90]
                                     [--out results.json]
    python benchmarks/bench_scale.py --small            # a CPU-sized check of the whole script

Stages, each through the sharded path (``fabric_jax.scale.sharding``) on the first N devices:

- ``solve``: ``sharded_solve`` of C perturbed user-study A-POMDPs (the library's candidates);
- ``train``: ``sharded_train_abps`` on a P × T × K grid (P policies: P solved perturbed
  models, the same for every device count; T types: the 16 known corners, then humans sampled from the trait cube; K
  sequential tasks per pair): the rollout of every pair plus the fit of both ABPS models.

Each stage runs once cold (compile + run) and ``--repeat`` times warm; the best warm time
gives the throughput (models/s, pairs/s, tasks/s, decision steps/s) in total and per device.
Run with ``--devices 1, 2, 4, 8`` on a multi-GPU host for the scaling efficiency
(per-device throughput relative to one device). Writes a JSON list of records (``--out``).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from fabric_jax.abps.library import Library
from fabric_jax.humans.model import known_types, sample_types
from fabric_jax.models.library import user_study_apomdp
from fabric_jax.models.perturb import perturb_batch
from fabric_jax.models.pomdp import stack
from fabric_jax.scale.sharding import make_mesh, sharded_solve, sharded_train_abps
from fabric_jax.sim import controllers as ctl
from fabric_jax.sim.rollout import Scenario
from fabric_jax.solvers.pbvi import PBVIConfig


def _grid(s: str):
    try:
        p, t, k = (int(x) for x in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--grid {s!r}: expected PxTxK, e.g. 20x16x90") from None
    if min(p, t, k) < 1:
        raise argparse.ArgumentTypeError(f"--grid {s!r}: every size must be >= 1")
    return p, t, k


def _timed(fn, repeat):
    t0 = time.perf_counter()
    out = fn()
    cold = time.perf_counter() - t0
    warm = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        warm.append(time.perf_counter() - t0)
    return out, cold, (min(warm) if warm else None)


def _types(n, key):
    kt = np.asarray(known_types().traits)
    if n <= kt.shape[0]:
        return kt[:n]
    extra = np.asarray(sample_types(key, n - kt.shape[0]).traits)
    return np.concatenate([kt, extra])


def _library(models, pols, n):
    """The first n solved candidates as an A-POMDP library (candidate i repeated if n > C)."""
    idx = np.arange(n) % int(models.batch_shape[0])
    take = lambda tree: jax.tree_util.tree_map(lambda x: np.asarray(x)[idx], tree)  # noqa: E731
    m, p = take(models), take(pols)
    rps = ctl.RobotPolicy(kind=np.full(n, ctl.APOMDP, np.int32), model=m, policy=p,
                          reactive_time_limit=np.full(n, 8.0, np.float32),
                          reactive_rules=np.full(n, ctl.TRIGGERS, np.int32))
    return Library(names=tuple(f"cand_{i:05d}" for i in range(n)), robot_policies=rps, models=m, policies=p,
                   kinds=np.full(n, ctl.APOMDP, np.int32), obs_model="user_study", report=pd.DataFrame())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--devices", type=int, default=None, help="use the first N devices (default: all)")
    ap.add_argument("--candidates", type=int, nargs="*", default=None,
                    help="candidate batch sizes (default 1024 10240; none: skip the stage)")
    ap.add_argument("--grid", type=_grid, nargs="*", default=None,
                    help="PxTxK grids, policies x types x tasks (default 20x16x90 20x160x90; none: skip)")
    ap.add_argument("--n-beliefs", type=int, default=None, help="default 256")
    ap.add_argument("--max-iter", type=int, default=None, help="default 200")
    ap.add_argument("--tol", type=float, default=0.01)
    ap.add_argument("--max-steps", type=int, default=None, help="decision steps per task (static; default 64)")
    ap.add_argument("--solve-chunk", type=int, default=256,
                    help="models per lax.map step per device (bounds the solver's memory; 0: the whole block)")
    ap.add_argument("--rollout-chunk", type=int, default=None, help="pairs per lax.map step per device")
    ap.add_argument("--repeat", type=int, default=1, help="warm runs after the cold one")
    ap.add_argument("--small", action="store_true",
                    help="CPU-sized defaults: candidates 16 64, grid 4x4x3 4x40x3, n_beliefs 16, max_iter 20, max_steps 32")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="JSON file for the records")
    a = ap.parse_args(argv)
    preset = (dict(candidates=[16, 64], grid=[(4, 4, 3), (4, 40, 3)], n_beliefs=16, max_iter=20, max_steps=32)
              if a.small else
              dict(candidates=[1024, 10240], grid=[(20, 16, 90), (20, 160, 90)], n_beliefs=256, max_iter=200,
                   max_steps=64))
    for k, v in preset.items():  # explicit options win over the preset
        if getattr(a, k) is None:
            setattr(a, k, v)

    mesh = make_mesh(a.devices)
    nd = int(mesh.shape["batch"])
    dev = mesh.devices.ravel()[0]
    common = dict(date=_dt.datetime.now().isoformat(timespec="seconds"), command=" ".join([sys.executable] + sys.argv),
                  platform=dev.platform, device_kind=dev.device_kind, n_devices=nd,
                  n_devices_visible=len(jax.devices()), jax=jax.__version__, host=platform.node())
    print(f"# bench_scale on {nd} x {dev.device_kind} ({dev.platform}); {len(jax.devices())} visible", flush=True)
    cfg = PBVIConfig(n_beliefs=a.n_beliefs, max_iter=a.max_iter, tol=a.tol)
    base = user_study_apomdp().as_jax()
    key = jax.random.PRNGKey(a.seed)
    k_pert, k_solve, k_types, k_roll = jax.random.split(key, 4)
    records = []

    def emit(rec):
        rec = {**common, **rec}
        records.append(rec)
        print(json.dumps(rec), flush=True)

    for c in a.candidates:
        models = perturb_batch(k_pert, base, int(c))
        jax.block_until_ready(models)
        chunk = min(a.solve_chunk, -(-int(c) // nd)) if a.solve_chunk else None
        pols, cold, warm = _timed(lambda: sharded_solve(models, cfg, k_solve, mesh=mesh, chunk=chunk), a.repeat)
        t = warm if warm is not None else cold
        conv = float(np.mean(np.asarray(pols.converged)))
        emit(dict(stage="solve", batch=int(c), n_beliefs=a.n_beliefs, max_iter=a.max_iter, tol=a.tol,
                  chunk=chunk, cold_s=round(cold, 3), warm_s=None if warm is None else round(warm, 3),
                  models_per_s=round(c / t, 2), models_per_s_per_device=round(c / t / nd, 2),
                  converged_fraction=conv, mean_iterations=float(np.mean(np.asarray(pols.iterations)))))
    if a.grid:  # the library: its own solve, 8 models per step, so it is the same for every device count
        need = max(p for p, _, _ in a.grid)
        lib_models = perturb_batch(k_pert, base, need)
        lib_pols = sharded_solve(lib_models, cfg, k_solve, mesh=mesh, chunk=min(8, need))

    sc = Scenario(max_steps=a.max_steps)
    for p, t_, k in a.grid:
        lib = _library(lib_models, lib_pols, p)
        types = _types(t_, k_types)
        (perf, obs, tt), cold, warm = _timed(
            lambda: sharded_train_abps(k_roll, lib, types, sc, n_tasks=k, mesh=mesh, chunk=a.rollout_chunk),
            a.repeat)
        t = warm if warm is not None else cold
        pairs, tasks, steps = p * t_, p * t_ * k, int(tt.n_steps.sum())
        emit(dict(stage="train", grid=f"{p}x{t_}x{k}", pairs=pairs, tasks=tasks, decision_steps=steps,
                  max_steps=a.max_steps, chunk=a.rollout_chunk, cold_s=round(cold, 3),
                  warm_s=None if warm is None else round(warm, 3), pairs_per_s=round(pairs / t, 2),
                  tasks_per_s=round(tasks / t, 1), steps_per_s=round(steps / t, 1),
                  tasks_per_s_per_device=round(tasks / t / nd, 1), steps_per_s_per_device=round(steps / t / nd, 1),
                  truncated_fraction=float(tt.truncated.mean()), mean_utility=float(tt.utility.mean())))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(records, f, indent=1)
    return records


if __name__ == "__main__":
    main()
