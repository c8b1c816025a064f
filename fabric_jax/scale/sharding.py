"""Batch axes sharded over a device mesh: candidate solves, rollout pairs, ABPS training.

Every batched stage of the pipeline is a map over independent elements (a candidate
model, a (policy, type, seed) pair) with one PRNG key per element. Here that map runs
on a 1-D ``jax.sharding.Mesh`` (axis ``"batch"``) of the host's devices:

1. the per-element keys are split from the caller's key for the *unpadded* batch
   (``jax.random.split(key, n)``, as the unsharded functions do), so padding never
   changes any real element's randomness;
2. the batch axis is padded to ``n_pad`` (a multiple of ``devices * chunk``) by repeating
   the last real element, and a mask marks the real elements;
3. the batched inputs are placed with ``NamedSharding(mesh, P("batch"))`` and the shared
   inputs (the policy library, the human types, the backend parameters) replicated;
4. a ``shard_map`` runs the vmapped kernel on each device's block (``lax.map`` over
   blocks of ``chunk`` elements when ``chunk`` is set), with no collective: each device
   iterates its own solver ``while_loop`` and stops when its own models converge;
5. the outputs come back sharded the same way and are gathered to the host with the
   padding stripped.

Identity across device counts: a real element's result depends only on its inputs, its
key and the shape of the program that computes it. Rollouts are bit-identical whatever
the batch size. The point-based solver's float32 contractions pick shape-dependent
kernels on XLA:CPU (a batch of 2 and one of 8 differ in the last bits), so with
``chunk=None`` solves agree to float rounding across device counts, and with ``chunk=c``
every device runs the same ``c``-model program: bit-identical for any device count.

The observation-model histogram is the one reduction: every device scatter-adds its
pairs' step codes into the [n_policies * n_types, n_codes] table (padding weighted 0)
and a ``psum`` over ``"batch"`` sums the tables (``shard_map`` with a collective), so
the step logs never leave the devices.
"""

from __future__ import annotations

import functools
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from fabric_jax.abps.observation_model import ObservationModel
from fabric_jax.abps.training import OBS_CODES, fit_grid, training_setup
from fabric_jax.humans.model import TableType
from fabric_jax.models.pomdp import POMDP
from fabric_jax.sim import rollout as _ro
from fabric_jax.sim.rollout import Scenario, n_humans, pair_grid
from fabric_jax.solvers import pbvi
from fabric_jax.solvers.pbvi import PBVIConfig
from fabric_jax.solvers.policy import Policy

__all__ = ["AXIS", "make_mesh", "padded_size", "pad_batch", "unpad", "element_keys", "shard_map_batch",
           "sharded_solve", "sharded_rollout_pairs", "observation_counts",
           "observation_model_from_counts", "sharded_train_abps", "fit_from_rollouts"]

AXIS = "batch"

try:  # jax >= 0.6: public
    _shard_map = jax.shard_map
except AttributeError:  # pragma: no cover
    from jax.experimental.shard_map import shard_map as _shard_map


# --------------------------------------------------------------------------- mesh, padding


def make_mesh(devices: int | Sequence | Mesh | None = None) -> Mesh:
    """A 1-D mesh (axis ``"batch"``) over this process's devices.

    devices: None (all ``jax.local_devices()``), an int N (the first N of them), a list of
    devices, or a Mesh (returned as is; it must have a ``"batch"`` axis).
    """
    if isinstance(devices, Mesh):
        if AXIS not in devices.axis_names:
            raise ValueError(f"make_mesh: the mesh has axes {devices.axis_names}, expected one named {AXIS!r}")
        return devices
    local = jax.local_devices()
    if devices is None:
        devs = local
    elif isinstance(devices, (int, np.integer)):
        if not 1 <= int(devices) <= len(local):
            raise ValueError(f"make_mesh: devices={devices} but this process has {len(local)} "
                             f"({local[0].platform}) devices")
        devs = local[: int(devices)]
    else:
        devs = list(devices)
        if not devs:
            raise ValueError("make_mesh: empty device list")
    return Mesh(np.asarray(devs, dtype=object), (AXIS,))


def _n_devices(mesh: Mesh) -> int:
    return int(mesh.shape[AXIS])


def padded_size(n: int, n_devices: int, chunk: int | None = None) -> tuple[int, int]:
    """(n_pad, per_device_chunk): n_pad is the smallest multiple of ``n_devices * c`` >= n, where
    c = ``chunk`` or, without one, ceil(n / n_devices) (one block per device)."""
    if n < 1:
        raise ValueError(f"padded_size: empty batch (n={n})")
    if chunk is not None and int(chunk) < 1:
        raise ValueError(f"padded_size: chunk must be >= 1 or None, got {chunk}")
    c = int(chunk) if chunk is not None else -(-n // n_devices)
    step = n_devices * c
    return -(-n // step) * step, c


def pad_batch(tree, n_pad: int):
    """Pad every leaf's leading axis from n to ``n_pad`` by repeating element n-1.

    Returns (padded tree, mask (n_pad,) bool: True for the real elements). All leaves must
    share the leading size n.
    """
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        raise ValueError("pad_batch: no array leaves")
    sizes = {int(np.shape(x)[0]) for x in leaves}
    if len(sizes) != 1:
        raise ValueError(f"pad_batch: leaves disagree on the batch size: {sorted(sizes)}")
    (n,) = sizes
    if n_pad < n:
        raise ValueError(f"pad_batch: n_pad={n_pad} < batch size {n}")
    idx = np.minimum(np.arange(n_pad), n - 1)
    mask = np.arange(n_pad) < n
    if n_pad == n:
        return tree, mask
    return jax.tree_util.tree_map(lambda x: x[idx] if isinstance(x, np.ndarray) else jnp.asarray(x)[idx], tree), mask


def unpad(tree, n: int):
    """The first ``n`` elements of every leaf (host numpy arrays)."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], tree)


def element_keys(key, n: int, keys=None):
    """Per-element keys: ``jax.random.split(key, n)`` (what the unsharded functions use), or the
    given ``keys`` (leading axis n; e.g. a process's slice of the global batch's keys)."""
    if keys is not None:
        if int(np.shape(keys)[0]) != n:
            raise ValueError(f"element_keys: {np.shape(keys)[0]} keys for a batch of {n}")
        return keys
    return jax.random.split(key, n)


# --------------------------------------------------------------------------- the generic sharded map


@functools.lru_cache(maxsize=None)
def _compiled_map(fn: Callable, mesh: Mesh, chunk: int | None, n_bcast: int, jit: Callable = jax.jit):
    """jit(shard_map(fn over device blocks [, lax.map over chunks])) for one (fn, mesh, chunk, jit)."""

    def local(batched, *bcast):
        if chunk is None:
            return fn(batched, *bcast)
        n_local = jax.tree_util.tree_leaves(batched)[0].shape[0]
        nb = n_local // chunk
        blocks = jax.tree_util.tree_map(lambda x: x.reshape((nb, chunk) + x.shape[1:]), batched)
        out = jax.lax.map(lambda b: fn(b, *bcast), blocks)
        return jax.tree_util.tree_map(lambda x: x.reshape((nb * chunk,) + x.shape[2:]), out)

    in_specs = (P(AXIS),) + (P(),) * n_bcast
    return jit(_shard_map(local, mesh=mesh, in_specs=in_specs, out_specs=P(AXIS), check_vma=False))


def _put(tree, sharding):
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), tree)


def shard_map_batch(fn: Callable, batched, *broadcast, mesh: Mesh | int | None = None, chunk: int | None = None,
                    gather: bool = True, jit: Callable = jax.jit):
    """Run ``fn(batched, *broadcast)`` with ``batched``'s leading axis sharded over ``mesh``.

    fn: a traceable function whose outputs all have the input's leading axis and whose element i
    depends only on element i of ``batched`` (e.g. a ``jax.vmap``); it should be a stable object
    (a module-level function or a cached partial) so its compile is reused.
    batched: a pytree of arrays with a common leading size n (keys included);
    broadcast: pytrees replicated on every device; chunk: elements per ``lax.map`` step on each
    device (None: the device's whole block at once); jit: the compiling wrapper (``jax.jit``, or e.g.
    ``pbvi.solver_jit`` with the solver's compiler options).
    Returns the outputs with the padding stripped: host numpy arrays (``gather=True``), or
    ``(outputs sharded on the mesh, n_pad, mask)`` with ``gather=False``.
    """
    mesh = make_mesh(mesh)
    n = int(np.shape(jax.tree_util.tree_leaves(batched)[0])[0])
    n_pad, c = padded_size(n, _n_devices(mesh), chunk)
    padded, mask = pad_batch(batched, n_pad)
    f = _compiled_map(fn, mesh, None if chunk is None else c, len(broadcast), jit)
    out = f(_put(padded, NamedSharding(mesh, P(AXIS))), *_put(broadcast, NamedSharding(mesh, P())))
    if not gather:
        return out, n_pad, mask
    return unpad(jax.device_get(out), n)


# --------------------------------------------------------------------------- solve


@functools.lru_cache(maxsize=None)
def _solve_kernel(config: PBVIConfig):
    core = functools.partial(pbvi.solve_kernel, config=config)

    def kernel(b):
        inp, keys = b
        return jax.vmap(core)(inp, keys)

    return kernel


def sharded_solve(models: POMDP, config: PBVIConfig | None = None, key=None, mesh: Mesh | int | None = None,
                  chunk: int | None = None, keys=None, validate: bool = True) -> Policy:
    """``solve_pomdp_batch`` with the model axis sharded over the mesh's devices.

    models: a stacked POMDP (leading axis N); model i uses ``jax.random.split(key, N)[i]``
    (or ``keys[i]``), as ``solve_pomdp_batch`` does. Returns a ``Policy`` with leading axis N
    (host arrays). chunk: models per ``lax.map`` step on each device; with it the result is
    bit-identical for every device count (see the module docstring). The memory plan
    (``pbvi.plan_inputs``) counts the models one device solves at once.
    """
    config = config or PBVIConfig()
    if validate:
        pbvi.check_batch(models, "sharded_solve")
    n = models.batch_shape[0]
    key = jax.random.PRNGKey(0) if key is None else key
    ks = element_keys(key, n, keys)
    inp = pbvi.solver_inputs(models, config)
    mesh = make_mesh(mesh)
    at_once = chunk or -(-n // _n_devices(mesh))
    plan = pbvi.plan_inputs(config, inp, at_once)
    # the solver's compiler options, under which its memory plan holds (pbvi.solver_jit)
    pol = shard_map_batch(_solve_kernel(plan.config), (inp, ks), mesh=mesh, chunk=chunk, jit=pbvi.solver_jit)
    return pol.replace(action_names=tuple(models.actions))


# --------------------------------------------------------------------------- rollouts


@functools.lru_cache(maxsize=None)
def _rollout_kernel(scenario: Scenario):
    def kernel(b, robot_policies, humans, bparams):
        keys, pid, tid = b
        return _ro.rollout_traced(keys, robot_policies, humans, pid, tid, bparams, scenario)

    return kernel


def _rollout_sharded(key, robot_policies, traits, policy_ids, type_ids, scenario, event_params, mesh, chunk,
                     keys, gather):
    _ro.check_batch(robot_policies, traits, policy_ids, type_ids)
    bparams = _ro.backend_params(scenario, event_params)
    n = int(np.shape(policy_ids)[0])
    ks = element_keys(key, n, keys)
    humans = traits if isinstance(traits, TableType) else jnp.asarray(traits, jnp.float32)
    batched = (ks, np.asarray(policy_ids, np.int32), np.asarray(type_ids, np.int32))
    return shard_map_batch(_rollout_kernel(scenario), batched, robot_policies, humans, bparams, mesh=mesh,
                           chunk=chunk, gather=gather)


def sharded_rollout_pairs(key, robot_policies, traits, policy_ids, type_ids, scenario: Scenario,
                          event_params=None, mesh: Mesh | int | None = None, chunk: int | None = None, keys=None):
    """``rollout_pairs`` with the pair axis sharded over the mesh's devices.

    Pair i uses ``jax.random.split(key, n_pairs)[i]`` (or ``keys[i]``), as ``rollout_pairs`` does,
    so the result equals it whatever the device count. Returns (StepLog, TaskLog), host arrays with
    leading axes (n_pairs, n_tasks[, max_steps]).
    """
    if int(np.shape(policy_ids)[0]) == 0:
        raise ValueError("sharded_rollout_pairs: no pairs")
    return _rollout_sharded(key, robot_policies, traits, policy_ids, type_ids, scenario, event_params, mesh,
                            chunk, keys, gather=True)


# --------------------------------------------------------------------------- observation histogram (collective)


@functools.lru_cache(maxsize=None)
def _counts_fn(mesh: Mesh, n_cells: int, n_codes: int):
    def local(codes, valid, cell, weight):
        c = jnp.clip(codes.reshape(codes.shape[0], -1).astype(jnp.int32), 0, n_codes - 1)
        m = valid.reshape(valid.shape[0], -1).astype(jnp.float32) * weight[:, None]
        idx = cell[:, None] * n_codes + c
        counts = jnp.zeros(n_cells * n_codes, jnp.float32).at[idx.ravel()].add(m.ravel())
        return jax.lax.psum(counts, AXIS).reshape(n_cells, n_codes)

    return jax.jit(_shard_map(local, mesh=mesh, in_specs=(P(AXIS), P(AXIS), P(AXIS), P(AXIS)), out_specs=P(),
                              check_vma=False))


def observation_counts(codes, valid, cell, mask, n_cells: int, n_codes: int, mesh: Mesh | int | None = None):
    """Histogram of step codes per cell, summed over every device (``psum``).

    codes, valid: (n_pad, ...) per-element step codes and real-step mask, sharded on the mesh's
    ``"batch"`` axis (or host arrays); cell: (n_pad,) int index of each element's histogram row
    (policy_id * n_types + type_id); mask: (n_pad,) bool, False for padding (weight 0).
    Codes outside [0, n_codes) must have been refused before (they are clipped here).
    Returns counts (n_cells, n_codes) float32 (exact integers below 2**24 per cell).
    """
    mesh = make_mesh(mesh)
    sh = NamedSharding(mesh, P(AXIS))
    args = [jax.device_put(x, sh) for x in (codes, valid, np.asarray(cell, np.int32),
                                            np.asarray(mask, np.float32))]
    return np.asarray(_counts_fn(mesh, int(n_cells), int(n_codes))(*args))


def observation_model_from_counts(counts, smoothing: float = 1.0) -> ObservationModel:
    """ObservationModel from counts [n_policies, n_types, n_codes]: (count + smoothing) / row total,
    the formula of ``fit_observation_model``."""
    if smoothing < 0:
        raise ValueError(f"observation_model_from_counts: smoothing must be >= 0, got {smoothing}")
    c = jnp.asarray(counts, jnp.float32) + float(smoothing)
    empty = np.argwhere(np.asarray(c.sum(-1)) <= 0)
    if empty.size:
        p, t = (int(i) for i in empty[0])
        raise ValueError(f"observation_model_from_counts: no step for (policy={p}, type={t}) and smoothing=0")
    return ObservationModel(log_probs=jnp.log(c) - jnp.log(c.sum(-1, keepdims=True)))


# --------------------------------------------------------------------------- ABPS training


def fit_from_rollouts(library, n_types: int, tasks, counts, n_tasks: int, perf_kind: str = "gaussian",
                      smoothing: float = 1.0, sigma_floor: float = 1e-3, type_names=()):
    """The ABPS models and task table of ``train_abps`` from the grid's TaskLog (policy-major
    pairs, leading axis n_policies * n_types) and the observation counts (n_p * n_t, n_codes)."""
    obs = observation_model_from_counts(np.asarray(counts).reshape(library.n_policies, int(n_types), -1), smoothing)
    return fit_grid(library, n_types, type_names, tasks, obs, n_tasks, perf_kind, sigma_floor)


def sharded_train_abps(key, library, types, scenario: Scenario | None = None, n_tasks: int = 90,
                       perf_kind: str = "gaussian", obs_code: str = "code6", smoothing: float = 1.0,
                       sigma_floor: float = 1e-3, return_logs: bool = False, type_names=None,
                       mesh: Mesh | int | None = None, chunk: int | None = None, max_rounds: int | None = None):
    """``train_abps`` with the (policy, type) pairs sharded over the mesh's devices.

    The grid is rolled out sharded (same per-pair keys as ``train_abps``); the observation
    histogram is reduced on the devices (``observation_counts``, a ``psum``) from the sharded
    step codes, so only the TaskLog and the [n_p, n_t, n_codes] counts reach the host. Returns
    (PerformanceModel, ObservationModel, task table) [+ (StepLog, TaskLog) with ``return_logs``],
    equal to ``train_abps``'s.
    """
    if max_rounds is not None:
        raise ValueError(f"sharded_train_abps: max_rounds={max_rounds!r}: the sharded grid runs each pair's tasks one "
                         "after another (no rounds); bounded rounds need one device (train_abps)")
    humans, names, sc = training_setup(library, types, scenario, n_tasks, perf_kind, obs_code, return_logs,
                                       type_names, caller="sharded_train_abps")
    mesh = make_mesh(mesh)
    n_t, n_p = n_humans(humans), library.n_policies
    pid, tid, _ = pair_grid(n_p, n_t)
    (steps, tasks), n_pad, mask = _rollout_sharded(key, library.robot_policies, humans, pid, tid, sc, None, mesh,
                                                   chunk, None, gather=False)
    cell, _ = pad_batch(pid * n_t + tid, n_pad)
    counts = observation_counts(getattr(steps, obs_code), steps.valid, cell, mask, n_p * n_t, OBS_CODES[obs_code],
                                mesh)
    n = pid.shape[0]
    tasks_h = unpad(jax.device_get(tasks), n)
    perf, obs, tt = fit_from_rollouts(library, n_t, tasks_h, counts, sc.n_tasks, perf_kind, smoothing, sigma_floor,
                                     names)
    if return_logs:
        return perf, obs, tt, (unpad(jax.device_get(steps), n), tasks_h)
    return perf, obs, tt
