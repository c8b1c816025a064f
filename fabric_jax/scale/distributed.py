"""Multi-process runs with JAX's distributed runtime: each process computes a block of the batch.

``init_distributed(conf)`` calls ``jax.distributed.initialize`` from the config's
``distributed`` group (``pipelines.config.DistributedConf``: coordinator, num_processes,
process_id, auto); with one process (the default) it does nothing.

The global batch (candidate models, or the (policy, type) pairs of the grid) is cut into
contiguous blocks, one per process (``process_block``). Each process draws its elements'
keys from the *global* split (``jax.random.split(key, N)[block]``), so the result does not
depend on the process count; it computes its block sharded over its own devices
(``sharding``), with no traffic between processes, and writes its block's outputs to
``<out_dir>/shard-PPPPP-of-NNNNN.npz`` (plus per-process parquet tables). After a barrier,
process 0 assembles the shards (``assemble_shards``) into the full arrays and tables.

Shard files hold ``cat/<name>`` arrays (one row per element, concatenated in global order),
``sum/<name>`` arrays (partial reductions, summed) and ``index`` (the elements' global
indices); assembly refuses missing, duplicate or inconsistent shards, naming the file.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Mapping

import jax
import numpy as np
import pandas as pd

from fabric_jax.scale import sharding as shd

__all__ = ["ProcessInfo", "DistributedError", "init_distributed", "process_info", "process_block", "barrier",
           "write_shard", "assemble_shards", "Shards", "distributed_solve", "distributed_train_abps"]

SHARD_PREFIX = "shard-"


class DistributedError(ValueError):
    """Bad distributed settings or shard files; the message names the field or file."""


@dataclasses.dataclass(frozen=True)
class ProcessInfo:
    """This process's place in the run: id, count, number of local devices."""

    process_id: int = 0
    num_processes: int = 1
    n_local_devices: int = 1

    @property
    def is_main(self) -> bool:
        return self.process_id == 0


def _get(conf, name, default=None):
    if conf is None:
        return default
    if isinstance(conf, Mapping):
        return conf.get(name, default)
    return getattr(conf, name, default)


def process_info() -> ProcessInfo:
    return ProcessInfo(jax.process_index(), jax.process_count(), jax.local_device_count())


def init_distributed(conf=None) -> ProcessInfo:
    """Start ``jax.distributed`` from a ``DistributedConf`` (or a mapping with its fields).

    auto=True: ``jax.distributed.initialize()`` with the cluster's auto-detection (SLURM,
    Open MPI, Kubernetes, TPU pods). Else with num_processes > 1: coordinator ("host:port")
    and process_id are required. num_processes None or 1 and auto False: no-op. Call before
    any JAX computation. On CPU the gloo collectives are selected (barriers need them).
    Idempotent: a second call returns the running process's info.
    """
    auto = bool(_get(conf, "auto", False))
    coord = _get(conf, "coordinator")
    n = _get(conf, "num_processes")
    pid = _get(conf, "process_id")
    if jax.distributed.is_initialized():
        return process_info()
    if not auto and (n is None or int(n) == 1) and coord is None:
        return process_info()
    kw: dict[str, Any] = {}
    if not auto:
        if n is None or int(n) < 1:
            raise DistributedError(f"distributed.num_processes must be >= 1, got {n!r}")
        if coord is None or ":" not in str(coord):
            raise DistributedError(f"distributed.coordinator must be 'host:port' when num_processes={n}, "
                                   f"got {coord!r}")
        if pid is None or not 0 <= int(pid) < int(n):
            raise DistributedError(f"distributed.process_id must be in [0, {int(n)}), got {pid!r}")
        kw = dict(coordinator_address=str(coord), num_processes=int(n), process_id=int(pid))
    else:  # explicit values still override what auto-detection would pick
        kw = {k: v for k, v in (("coordinator_address", coord), ("num_processes", n), ("process_id", pid))
              if v is not None}
    if jax.config.jax_cpu_collectives_implementation in (None, "none", ""):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kw)
    return process_info()


def process_block(n: int, info: ProcessInfo | None = None) -> tuple[int, int]:
    """[start, stop) of this process's contiguous block of an n-element batch (sizes differ by <= 1)."""
    info = info or process_info()
    bounds = np.linspace(0, n, info.num_processes + 1).round().astype(int)
    return int(bounds[info.process_id]), int(bounds[info.process_id + 1])


def barrier(name: str, info: ProcessInfo | None = None) -> None:
    """Wait until every process reaches ``name`` (no-op with one process)."""
    info = info or process_info()
    if info.num_processes > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _shard_name(pid: int, n: int) -> str:
    return f"{SHARD_PREFIX}{pid:05d}-of-{n:05d}"


def write_shard(out_dir, index, cat: Mapping[str, Any] | None = None, sums: Mapping[str, Any] | None = None,
                tables: Mapping[str, pd.DataFrame] | None = None, meta: Mapping | None = None,
                info: ProcessInfo | None = None) -> Path:
    """Write this process's shard: ``index`` (its elements' global indices), per-element arrays
    ``cat`` (leading axis len(index)), partial sums ``sums``, parquet ``tables``. Atomic (tmp + rename).
    Returns the .npz path."""
    info = info or process_info()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    index = np.asarray(index, np.int64)
    payload = {"index": index}
    for k, v in (cat or {}).items():
        a = np.asarray(v)
        if a.shape[:1] != index.shape:
            raise DistributedError(f"write_shard: cat[{k!r}] has shape {a.shape}, expected leading {index.shape[0]}")
        payload[f"cat/{k}"] = a
    for k, v in (sums or {}).items():
        payload[f"sum/{k}"] = np.asarray(v)
    head = dict(process_id=info.process_id, num_processes=info.num_processes, n_local_devices=info.n_local_devices,
                **(meta or {}))
    payload["meta"] = np.frombuffer(json.dumps(head).encode(), np.uint8)
    name = _shard_name(info.process_id, info.num_processes)
    for t, df in (tables or {}).items():
        p = out / f"{t}-{name}.parquet"
        df.to_parquet(str(p) + ".tmp")
        os.replace(str(p) + ".tmp", p)
    path = out / f"{name}.npz"
    tmp = out / f"{name}.tmp.npz"
    np.savez(tmp, **payload)
    os.replace(tmp, path)
    return path


@dataclasses.dataclass(frozen=True)
class Shards:
    """Assembled shards: arrays (cat in global order, sum summed), tables (concatenated), meta."""

    arrays: dict
    tables: dict
    meta: dict
    n: int


def assemble_shards(out_dir, expect_processes: int | None = None) -> Shards:
    """Read every ``shard-*.npz`` of ``out_dir`` and assemble them.

    Checks: every shard says the same process count, all process ids are there exactly once
    (and equal ``expect_processes`` if given), the global indices cover 0..N-1 exactly once, and
    the same names in every shard. cat arrays come back in global index order; sum arrays summed;
    tables (``<name>-shard-*.parquet``) concatenated in process order.
    """
    out = Path(out_dir)
    files = sorted(p for p in out.glob(f"{SHARD_PREFIX}*-of-*.npz") if ".tmp" not in p.name)
    if not files:
        raise DistributedError(f"{out}: no shard files ({SHARD_PREFIX}*.npz)")
    metas, datas = [], []
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        if "index" not in d or "meta" not in d:
            raise DistributedError(f"{f}: not a shard file (no 'index'/'meta')")
        metas.append(json.loads(bytes(d.pop("meta")).decode()))
        datas.append(d)
    counts = {m["num_processes"] for m in metas}
    if len(counts) != 1:
        raise DistributedError(f"{out}: shards from runs of different process counts {sorted(counts)}")
    (n_proc,) = counts
    if expect_processes is not None and n_proc != expect_processes:
        raise DistributedError(f"{out}: shards of a {n_proc}-process run, expected {expect_processes}")
    ids = sorted(m["process_id"] for m in metas)
    if ids != list(range(n_proc)):
        missing = sorted(set(range(n_proc)) - set(ids))
        raise DistributedError(f"{out}: shards of processes {missing} missing (have {ids})")
    keys = set(datas[0])
    for f, d in zip(files, datas):
        if set(d) != keys:
            raise DistributedError(f"{f}: holds {sorted(set(d) ^ keys)} unlike {files[0].name}")
    index = np.concatenate([d["index"] for d in datas])
    n = int(index.size)
    if not np.array_equal(np.sort(index), np.arange(n)):
        vals, cnt = np.unique(index, return_counts=True)
        missing = np.setdiff1d(np.arange(n), vals)
        raise DistributedError(f"{out}: global indices do not cover 0..{n - 1} once (duplicated "
                               f"{vals[cnt > 1][:5].tolist()}, missing {missing[:5].tolist()})")
    order = np.argsort(index, kind="stable")
    arrays = {}
    for k in sorted(keys - {"index"}):
        kind, name = k.split("/", 1)
        if kind == "cat":
            arrays[name] = np.concatenate([d[k] for d in datas])[order]
        else:
            arrays[name] = np.sum([d[k] for d in datas], axis=0)
    tables = {}
    for p in sorted(out.glob(f"*-{SHARD_PREFIX}*-of-*.parquet")):
        t = p.name.split(f"-{SHARD_PREFIX}")[0]
        tables.setdefault(t, []).append(pd.read_parquet(p))
    tables = {t: pd.concat(v, ignore_index=True) for t, v in tables.items()}
    meta = {k: v for k, v in metas[0].items() if k not in ("process_id", "n_local_devices")}
    return Shards(arrays=arrays, tables=tables, meta=meta, n=n)


# --------------------------------------------------------------------------- stages


def _flat(tree, prefix):
    """{prefix.field: array} of a NamedTuple / registered dataclass of arrays (None leaves dropped)."""
    d = tree._asdict() if hasattr(tree, "_asdict") else {f.name: getattr(tree, f.name)
                                                          for f in dataclasses.fields(tree)}
    return {f"{prefix}.{k}": np.asarray(v) for k, v in d.items()
            if v is not None and not isinstance(v, (str, tuple))}


def _unflat(arrays, prefix, cls, **extra):
    kw = {k.split(".", 1)[1]: v for k, v in arrays.items() if k.startswith(prefix + ".")}
    if hasattr(cls, "_fields"):
        return cls(**{f: kw.get(f) for f in cls._fields})
    return cls(**kw, **extra)


def _check_size(n, info, what):
    if n < info.num_processes:
        raise DistributedError(f"{n} {what} for {info.num_processes} processes (each process needs at least one)")


def distributed_solve(models, config=None, key=None, out_dir=None, info: ProcessInfo | None = None,
                      chunk: int | None = None, mesh=None):
    """Solve a stacked POMDP batch across processes; process 0 returns the full ``Policy``
    (equal to a one-process ``sharded_solve``), the others None. Shards go to ``out_dir``."""
    from fabric_jax.solvers.policy import Policy

    info = info or process_info()
    if out_dir is None:
        raise DistributedError("distributed_solve: out_dir is required (the shards' directory)")
    n = models.batch_shape[0]
    key = jax.random.PRNGKey(0) if key is None else key
    keys = jax.random.split(key, n)
    _check_size(n, info, "models")
    a, b = process_block(n, info)
    if b > a:
        block = jax.tree_util.tree_map(lambda x: x[a:b], models)
        pol = shd.sharded_solve(block, config, mesh=mesh, chunk=chunk, keys=keys[a:b])
        write_shard(out_dir, np.arange(a, b), cat=_flat(pol, "policy"), meta=dict(stage="solve", n=n), info=info)
    barrier("fabric_jax.distributed_solve", info)
    if not info.is_main:
        return None
    sh = assemble_shards(out_dir, info.num_processes)
    if sh.n != n:
        raise DistributedError(f"{out_dir}: shards hold {sh.n} models, the batch has {n}")
    return _unflat(sh.arrays, "policy", Policy, action_names=tuple(models.actions))


def distributed_train_abps(key, library, types, out_dir, scenario=None, n_tasks: int = 90,
                           perf_kind: str = "gaussian", obs_code: str = "code6", smoothing: float = 1.0,
                           sigma_floor: float = 1e-3, type_names=None, info: ProcessInfo | None = None,
                           chunk: int | None = None, mesh=None):
    """``train_abps`` across processes: each process rolls out its block of the policy-major grid
    (global per-pair keys), reduces its observation counts on its devices and writes its shard
    (TaskLog arrays, partial counts, ``tasks-shard-*.parquet``). Process 0 assembles them, fits
    both models and writes ``tasks.parquet``; it returns (PerformanceModel, ObservationModel, task
    table), the others None."""
    from fabric_jax.abps.training import OBS_CODES, training_setup
    from fabric_jax.abps.tables import task_table
    from fabric_jax.sim.rollout import TaskLog, n_humans, pair_grid

    info = info or process_info()
    if obs_code not in OBS_CODES:
        raise DistributedError(f"distributed_train_abps: obs_code must be one of {tuple(OBS_CODES)}, got {obs_code!r}")
    humans, names, sc = training_setup(library, types, scenario, n_tasks, perf_kind, obs_code, False, type_names,
                                       caller="distributed_train_abps")
    n_t, n_p = n_humans(humans), library.n_policies
    pid, tid, _ = pair_grid(n_p, n_t)
    n = pid.shape[0]
    keys = jax.random.split(key, n)
    _check_size(n, info, "pairs")
    a, b = process_block(n, info)
    mesh = shd.make_mesh(mesh)
    if b > a:
        (steps, tasks), n_pad, mask = shd._rollout_sharded(None, library.robot_policies, humans, pid[a:b], tid[a:b],
                                                           sc, None, mesh, chunk, keys[a:b], gather=False)
        cell, _ = shd.pad_batch(pid[a:b] * n_t + tid[a:b], n_pad)
        counts = shd.observation_counts(getattr(steps, obs_code), steps.valid, cell, mask, n_p * n_t,
                                        OBS_CODES[obs_code], mesh)
        tasks_h = shd.unpad(jax.device_get(tasks), b - a)
        tt = task_table(tasks_h)
        tt["pair"] += a
        write_shard(out_dir, np.arange(a, b), cat=_flat(tasks_h, "tasks"), sums={"obs_counts": counts},
                    tables={"tasks": tt}, meta=dict(stage="train_abps", n=n, n_policies=n_p, n_types=n_t,
                                                    obs_code=obs_code), info=info)
    barrier("fabric_jax.distributed_train_abps", info)
    if not info.is_main:
        return None
    sh = assemble_shards(out_dir, info.num_processes)
    if sh.n != n:
        raise DistributedError(f"{out_dir}: shards hold {sh.n} pairs, the grid has {n}")
    tasks_all = _unflat(sh.arrays, "tasks", TaskLog)
    perf, obs, tt = shd.fit_from_rollouts(library, n_t, tasks_all, sh.arrays["obs_counts"], sc.n_tasks, perf_kind,
                                          smoothing, sigma_floor, names)
    tt.to_parquet(Path(out_dir) / "tasks.parquet")
    return perf, obs, tt
