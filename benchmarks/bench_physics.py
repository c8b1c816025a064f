"""Physics and rollout throughput of the conveyor environment (MJX and event backends).

    python benchmarks/bench_physics.py [--batches 1000,8000,32000,128000] [--backends mjx,event]
        [--ticks 50] [--max-steps 64] [--grid] [--grid-tasks 90] [--out results.json]

Measured (compile excluded: every function runs once before it is timed; compile time reported):

- ``bare``: the MJX scene alone, ``vmap`` of a ``lax.scan`` of ``physics.env_step`` over --ticks
  control ticks (human and robot both grasping): physics steps/s = batch x ticks x n_substeps / s;
- ``rollout``: ``rollout_pairs`` over a batch of (policy, type) pairs, one task of --max-steps
  decision steps, ``log_steps=False``: tasks/s, decisions/s, and simulated physics steps/s
  (simulated seconds / timestep / s: the useful physics; the tick loop of a batch runs as long as
  its slowest pair's step, so the executed steps are more);
- ``grid`` (--grid): the paper's training grid, 20 policies x 16 types x --grid-tasks tasks (90 in
  the paper: 28,800 tasks), one ``rollout`` with the MJX backend: wall time.

Policies: 18 A-POMDP entries (alpha sets padded to --alphas vectors, the library's size) +
reactive + no robot; types: the 16 corners (grid) or random interior types (rollout).
Reports the device, the scene's contact pairs and contacts per step, the batch sizes, date,
command and the machine's load average.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import sys
import time

import numpy as np


def library(n_apomdp: int, n_alphas: int):
    """The benchmark's policy library: n_apomdp A-POMDP entries (alpha sets of n_alphas vectors,
    no solve), reactive and no robot, stacked."""
    import jax.numpy as jnp

    from fabric_jax.models.library import user_study_apomdp
    from fabric_jax.models.pomdp import stack
    from fabric_jax.sim import controllers as ctl
    from fabric_jax.solvers.policy import Policy

    model = user_study_apomdp()
    m = model.as_jax()
    r = jnp.sum(m.T * m.R, -1)  # (A, S): one vector per action, tiled to the library's size
    reps = -(-n_alphas // r.shape[0])
    alphas = jnp.tile(r, (reps, 1))[:n_alphas] * (1.0 + 0.01 * jnp.arange(n_alphas)[:, None] % 7)
    acts = jnp.tile(jnp.arange(r.shape[0], dtype=jnp.int32), reps)[:n_alphas]
    pol = Policy(alphas=alphas, actions=acts, valid=jnp.ones(n_alphas, bool), lower=jnp.float32(0),
                 upper=jnp.float32(0), iterations=jnp.int32(0), converged=jnp.bool_(False))
    kinds = [ctl.APOMDP] * n_apomdp + [ctl.REACTIVE, ctl.NONE]
    return stack([ctl.make_robot_policy(k, model, pol) for k in kinds])


def _timed(fn, *args):
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, first, time.perf_counter() - t0


def bench_bare(batch: int, ticks: int, scene_cfg):
    import jax

    from fabric_jax.sim import physics as P
    from fabric_jax.sim.mjx_backend import scene_params
    from fabric_jax.sim.tasks import default_task_config

    params = scene_params(scene_cfg, default_task_config())
    actors = P.actor_params()

    def run(key):
        s = P.env_reset(key, params, 0)

        def body(s, x):
            k, i = x
            cmd = jax.numpy.where(i == 0, P.H_GRASP, P.NO_CHANGE)
            s, ev = P.env_step(k, params, actors, s, cmd, jax.numpy.where(i == 0, P.R_GRASP, P.NO_CHANGE))
            return s, ev.subtask_success

        return jax.lax.scan(body, s, (jax.random.split(key, ticks), jax.numpy.arange(ticks)))[0].t

    f = jax.jit(jax.vmap(run))
    keys = jax.random.split(jax.random.key(0), batch)
    _, first, wall = _timed(f, keys)
    n = batch * ticks * scene_cfg.n_substeps
    data = P.env_reset(keys[0], params, 0).data
    return {"kind": "bare", "backend": "mjx", "batch": batch, "ticks": ticks, "physics_steps": n,
            "wall_s": wall, "compile_s": first - wall, "physics_steps_per_s": n / wall,
            "contacts_per_step": P.contact_count(data), "contact_pairs": params.npair}


def bench_rollout(backend: str, batch: int, max_steps: int, lib, scene_cfg, n_tasks: int = 1,
                  grid: bool = False):
    import jax

    from fabric_jax.humans.model import known_types, sample_types
    from fabric_jax.sim.rollout import Scenario, pair_grid, rollout_pairs

    sc = Scenario(n_tasks=n_tasks, max_steps=max_steps, backend=backend, scene=scene_cfg, log_steps=False,
                  log_poses=False, task_ids=tuple(range(29)))
    n_pol = int(np.shape(lib.kind)[0])
    if grid:
        types = known_types().traits
        pid, tid, _ = pair_grid(n_pol, 16)
    else:
        types = sample_types(jax.random.key(1), 64).traits
        pid = (np.arange(batch) % n_pol).astype(np.int32)
        tid = (np.arange(batch) % 64).astype(np.int32)
    fn = lambda k: rollout_pairs(k, lib, types, pid, tid, sc)[1]
    tasks, first, wall = _timed(fn, jax.random.key(0))
    n_pairs = len(pid)
    n_dec = int(np.asarray(tasks.n_steps).sum())
    sim_s = float(np.asarray(tasks.duration).sum())
    return {"kind": "grid" if grid else "rollout", "backend": backend, "batch": n_pairs, "n_tasks": n_tasks,
            "max_steps": max_steps, "wall_s": wall, "compile_s": first - wall, "tasks": n_pairs * n_tasks,
            "tasks_per_s": n_pairs * n_tasks / wall, "decisions_per_s": n_dec / wall,
            "simulated_s": sim_s, "sim_physics_steps_per_s": sim_s / scene_cfg.timestep / wall,
            "mean_subtasks": float(np.asarray(tasks.n_subtasks).mean()),
            "truncated": float(np.asarray(tasks.truncated).mean())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1000,8000,32000,128000", help="comma-separated batch sizes")
    ap.add_argument("--backends", default="mjx,event", help="rollout backends to time (mjx, event)")
    ap.add_argument("--ticks", type=int, default=50, help="control ticks of the bare physics run")
    ap.add_argument("--max-steps", type=int, default=64, help="decision steps per task in the rollout runs")
    ap.add_argument("--alphas", type=int, default=200, help="alpha vectors per A-POMDP policy")
    ap.add_argument("--no-bare", action="store_true", help="skip the bare physics measurement")
    ap.add_argument("--grid", action="store_true", help="time the paper grid (20 x 16 x --grid-tasks) with mjx")
    ap.add_argument("--grid-tasks", type=int, default=90)
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args(argv)

    import jax

    from fabric_jax.sim.scene import SceneConfig

    scene_cfg = SceneConfig()
    batches = [int(b) for b in args.batches.split(",") if b]
    backends = [b for b in args.backends.split(",") if b]
    dev = jax.devices()[0]
    res = {"benchmark": "bench_physics", "date": datetime.datetime.now().isoformat(timespec="seconds"),
           "command": " ".join([os.path.basename(sys.executable)] + sys.argv), "device": str(dev),
           "device_kind": dev.device_kind, "platform": dev.platform, "jax": jax.__version__,
           "load_avg": os.getloadavg(), "scene": dataclasses.asdict(scene_cfg) | {"control_dt": scene_cfg.control_dt},
           "results": []}
    lib = library(18, args.alphas)

    def report(r):
        res["results"].append(r)
        rate = r.get("physics_steps_per_s") or r.get("sim_physics_steps_per_s")
        print(f"{r['kind']:8s} {r['backend']:6s} batch {r['batch']:>7d}  wall {r['wall_s']:8.3f} s  "
              f"compile {r['compile_s']:7.1f} s  physics {rate:12.4g} steps/s"
              + (f"  tasks/s {r['tasks_per_s']:10.4g}" if "tasks_per_s" in r else "")
              + (f"  contacts {r['contacts_per_step']}" if "contacts_per_step" in r else ""), flush=True)

    for b in batches:
        if not args.no_bare:
            report(bench_bare(b, args.ticks, scene_cfg))
        for be in backends:
            report(bench_rollout(be, b, args.max_steps, lib, scene_cfg))
    if args.grid:
        r = bench_rollout("mjx", 0, args.max_steps, lib, scene_cfg, n_tasks=args.grid_tasks, grid=True)
        r["goal_s"] = 20.0 * args.grid_tasks / 90
        report(r)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2, default=float)
    return res


if __name__ == "__main__":
    main()
