"""Finite POMDPs and MDPs as immutable pytrees, with validation and stacking.

Conventions (every module of fabric_jax uses them):

- ``T[a, s, s']`` = P(s' | s, a), shape ``(A, S, S)``.
- ``O[a, s', z]`` = P(z | s', a), shape ``(A, S, Z)``: the observation is emitted
  by the *next* state, after action ``a``.
- ``R[a, s, s']`` = reward for taking ``a`` in ``s`` and landing in ``s'``,
  shape ``(A, S, S)``. The reference POMDPX files give rewards on
  (action, next state): those are broadcast over ``s``. Cassandra files that
  give rewards on (action, state) are broadcast over ``s'``.
  ``expected_reward(model)[a, s]`` = sum_s' T[a,s,s'] R[a,s,s'].
- ``gamma`` in (0, 1]; ``b0`` the initial belief (POMDP) or initial state
  distribution (MDP), shape ``(S,)``.
- State / action / observation names are static metadata (tuples of str),
  not pytree leaves, so a stacked batch of models shares them.

A batch of models with equal shapes and names is one pytree whose array leaves
carry a leading batch axis (``stack``); ``jax.vmap`` maps over it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import struct

__all__ = [
    "POMDP",
    "SparsePOMDP",
    "sparsify",
    "MDP",
    "ModelError",
    "Problem",
    "validate",
    "check",
    "stack",
    "unstack",
    "expected_reward",
    "normalise_rows",
    "float32_problems",
    "DEFAULT_ATOL",
]

DEFAULT_ATOL = 1e-6


class ModelError(ValueError):
    """A model failed validation. ``problems`` lists every problem found."""

    def __init__(self, problems: Sequence["Problem"], source: str | None = None):
        self.problems = list(problems)
        self.source = source
        head = f"{source}: " if source else ""
        lines = [f"{head}invalid model, {len(self.problems)} problem(s):"]
        lines += [f"  - {p}" for p in self.problems]
        super().__init__("\n".join(lines))


@dataclasses.dataclass(frozen=True)
class Problem:
    """One validation problem: where (``field`` and index names) and what."""

    field: str
    location: str
    message: str

    def __str__(self) -> str:
        loc = f"[{self.location}]" if self.location else ""
        return f"{self.field}{loc}: {self.message}"


class _Named:
    """What the dense and the sparse POMDP share: the observation count and name lookups."""

    @property
    def n_obs(self) -> int:
        return int(np.shape(self.O)[-1])

    def state_index(self, name: str) -> int:
        return _index(self.states, name, "state")

    def action_index(self, name: str) -> int:
        return _index(self.actions, name, "action")

    def obs_index(self, name: str) -> int:
        return _index(self.observations, name, "observation")


@struct.dataclass
class POMDP(_Named):
    """A finite POMDP. Arrays may carry leading batch axes (see ``stack``).

    T: (..., A, S, S); O: (..., A, S, Z); R: (..., A, S, S); gamma: (...,); b0: (..., S).
    """

    T: Any  # (..., A, S, S) P(s' | s, a)
    O: Any  # (..., A, S, Z) P(z | s', a)
    R: Any  # (..., A, S, S) reward of (a, s, s')
    gamma: Any  # (...,) discount
    b0: Any  # (..., S) initial belief
    states: tuple[str, ...] = struct.static_field(default=())
    actions: tuple[str, ...] = struct.static_field(default=())
    observations: tuple[str, ...] = struct.static_field(default=())
    name: str = struct.static_field(default="")

    @property
    def n_states(self) -> int:
        return int(np.shape(self.T)[-1])

    @property
    def n_actions(self) -> int:
        return int(np.shape(self.T)[-3])

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(np.shape(self.T)[:-3])

    def as_numpy(self, dtype=np.float64) -> "POMDP":
        return self.replace(
            T=np.asarray(self.T, dtype), O=np.asarray(self.O, dtype), R=np.asarray(self.R, dtype),
            gamma=np.asarray(self.gamma, dtype), b0=np.asarray(self.b0, dtype),
        )

    def as_jax(self, dtype=jnp.float32) -> "POMDP":
        return self.replace(
            T=jnp.asarray(self.T, dtype), O=jnp.asarray(self.O, dtype), R=jnp.asarray(self.R, dtype),
            gamma=jnp.asarray(self.gamma, dtype), b0=jnp.asarray(self.b0, dtype),
        )


@struct.dataclass
class SparsePOMDP(_Named):
    """A finite POMDP with T as successor lists and rewards as expected rewards, for models whose dense
    ``T``/``R`` (A, S, S) would not fit (RockSample(7,8): 12,545 states). Leading batch axes as ``POMDP``.

    succ_idx: (..., A, S, k) int32 the successors s' of each (a, s) row; succ_val: (..., A, S, k)
    P(s' | s, a) (padding entries: probability 0, any index); O: (..., A, S, Z) P(z | s', a);
    r: (..., A, S) expected reward of taking a in s; gamma: (...,); b0: (..., S).
    ``to_dense()`` gives the ``POMDP`` with ``R[a, s, s'] = r[a, s]`` (same values for every policy).
    """

    succ_idx: Any  # (..., A, S, k) int32 successor states
    succ_val: Any  # (..., A, S, k) their probabilities
    O: Any  # (..., A, S, Z) P(z | s', a)
    r: Any  # (..., A, S) expected reward of (a, s)
    gamma: Any  # (...,) discount
    b0: Any  # (..., S) initial belief
    states: tuple[str, ...] = struct.static_field(default=())
    actions: tuple[str, ...] = struct.static_field(default=())
    observations: tuple[str, ...] = struct.static_field(default=())
    name: str = struct.static_field(default="")

    @property
    def n_states(self) -> int:
        return int(np.shape(self.r)[-1])

    @property
    def n_actions(self) -> int:
        return int(np.shape(self.r)[-2])

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(np.shape(self.r)[:-2])

    def dense_bytes(self, itemsize: int = 8) -> int:
        """Bytes the dense ``T`` and ``R`` of ``to_dense()`` would take (per model)."""
        return 2 * self.n_actions * self.n_states ** 2 * itemsize

    def to_dense(self) -> POMDP:
        """The same model as a dense float64 ``POMDP`` (only for models that fit; unbatched)."""
        if self.batch_shape:
            raise ValueError(f"SparsePOMDP.to_dense: batch shape {self.batch_shape}; convert models one by one")
        A, S = self.n_actions, self.n_states
        T = np.zeros((A, S, S))
        idx = np.asarray(self.succ_idx, np.int64)
        np.add.at(T, (np.arange(A)[:, None, None], np.arange(S)[None, :, None], idx),
                  np.asarray(self.succ_val, np.float64))
        r = np.asarray(self.r, np.float64)
        return POMDP(T=T, O=np.asarray(self.O, np.float64), R=np.repeat(r[:, :, None], S, axis=2),
                     gamma=np.asarray(self.gamma, np.float64), b0=np.asarray(self.b0, np.float64),
                     states=self.states, actions=self.actions, observations=self.observations, name=self.name)


def sparsify(model: POMDP) -> SparsePOMDP:
    """The ``SparsePOMDP`` of a dense, unbatched ``POMDP`` (k = the most non-zeros of a T row; rewards
    ``expected_reward(model)``): equal values for every policy."""
    if model.batch_shape:
        raise ValueError(f"sparsify: batch shape {model.batch_shape}; convert models one by one")
    T = np.asarray(model.T, np.float64)
    k = max(1, int((T != 0).sum(-1).max()))
    idx = np.argsort(T == 0, axis=-1, kind="stable")[..., :k]  # non-zeros first, in index order
    return SparsePOMDP(succ_idx=idx.astype(np.int32), succ_val=np.take_along_axis(T, idx, axis=-1),
                       O=np.asarray(model.O, np.float64), r=np.asarray(expected_reward(model), np.float64),
                       gamma=np.asarray(model.gamma, np.float64), b0=np.asarray(model.b0, np.float64),
                       states=model.states, actions=model.actions, observations=model.observations, name=model.name)


@struct.dataclass
class MDP:
    """A finite MDP. T: (..., A, S, S); R: (..., A, S, S); gamma: (...,); b0: (..., S)."""

    T: Any  # (..., A, S, S) P(s' | s, a)
    R: Any  # (..., A, S, S) reward of (a, s, s')
    gamma: Any  # (...,) discount
    b0: Any  # (..., S) initial state distribution
    states: tuple[str, ...] = struct.static_field(default=())
    actions: tuple[str, ...] = struct.static_field(default=())
    name: str = struct.static_field(default="")

    @property
    def n_states(self) -> int:
        return int(np.shape(self.T)[-1])

    @property
    def n_actions(self) -> int:
        return int(np.shape(self.T)[-3])

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(np.shape(self.T)[:-3])

    def state_index(self, name: str) -> int:
        return _index(self.states, name, "state")

    def action_index(self, name: str) -> int:
        return _index(self.actions, name, "action")

    def as_numpy(self, dtype=np.float64) -> "MDP":
        return self.replace(
            T=np.asarray(self.T, dtype), R=np.asarray(self.R, dtype),
            gamma=np.asarray(self.gamma, dtype), b0=np.asarray(self.b0, dtype),
        )

    def as_jax(self, dtype=jnp.float32) -> "MDP":
        return self.replace(
            T=jnp.asarray(self.T, dtype), R=jnp.asarray(self.R, dtype),
            gamma=jnp.asarray(self.gamma, dtype), b0=jnp.asarray(self.b0, dtype),
        )


def _index(names: Sequence[str], name: str, kind: str) -> int:
    try:
        return list(names).index(name)
    except ValueError:
        raise KeyError(f"unknown {kind} {name!r}; known: {', '.join(names)}") from None


def expected_reward(model: POMDP | MDP):
    """r[..., a, s] = sum_s' T[a,s,s'] R[a,s,s'] (same array library as the model)."""
    xp = jnp if isinstance(model.T, jax.Array) else np
    return xp.sum(model.T * model.R, axis=-1)


# --------------------------------------------------------------------------- validation


def _names_for(names: Sequence[str], n: int, prefix: str) -> list[str]:
    return list(names) if len(names) == n else [f"{prefix}{i}" for i in range(n)]


def _check_table(problems, field, arr, dims, labels, atol, stochastic=True):
    """Negative/NaN entries and rows not summing to one in a stochastic table."""
    arr = np.asarray(arr, dtype=np.float64)
    bad_nan = ~np.isfinite(arr)
    for idx in zip(*np.nonzero(bad_nan)):
        problems.append(Problem(field, _loc(dims, labels, idx), f"entry is {arr[idx]} (expected a finite number)"))
    if not stochastic:
        return
    bad_neg = np.isfinite(arr) & (arr < 0)
    for idx in zip(*np.nonzero(bad_neg)):
        problems.append(Problem(field, _loc(dims, labels, idx), f"entry is {arr[idx]:g} (expected >= 0)"))
    sums = np.where(bad_nan, 0.0, arr).sum(axis=-1)
    bad_rows = np.abs(sums - 1.0) > atol
    for idx in zip(*np.nonzero(bad_rows)):
        problems.append(
            Problem(field, _loc(dims[:-1], labels[:-1], idx), f"row sums to {sums[idx]:.9g} (expected 1 ± {atol:g})")
        )


def _loc(dims, labels, idx):
    return ", ".join(f"{d}={lab[i]}" for d, lab, i in zip(dims, labels, idx))


def _validate_sparse(model: SparsePOMDP, atol: float) -> list[Problem]:
    problems: list[Problem] = []
    r = np.asarray(model.r)
    if r.ndim != 2:
        return [Problem("r", "", f"shape {r.shape} (expected (A, S))")]
    A, S = r.shape
    sn, an = _names_for(model.states, S, "s"), _names_for(model.actions, A, "a")
    idx, val = np.asarray(model.succ_idx), np.asarray(model.succ_val)
    if idx.ndim != 3 or idx.shape[:2] != (A, S) or val.shape != idx.shape:
        return [Problem("succ_idx", "", f"shapes {idx.shape} / succ_val {val.shape} (expected (A={A}, S={S}, k))")]
    if not np.issubdtype(idx.dtype, np.integer):
        problems.append(Problem("succ_idx", "", f"dtype {idx.dtype} (expected integers)"))
    else:
        for loc in zip(*np.nonzero((idx < 0) | (idx >= S))):
            problems.append(Problem("succ_idx", _loc(("a", "s"), (an, sn), loc[:2]),
                                    f"successor {int(idx[loc])} out of range 0..{S - 1}"))
    _check_table(problems, "succ_val", val, ("a", "s", "k"), (an, sn, [str(i) for i in range(val.shape[2])]), atol)
    _check_table(problems, "r", r, ("a", "s"), (an, sn), atol, stochastic=False)
    O = np.asarray(model.O)
    if O.ndim != 3 or O.shape[:2] != (A, S):
        problems.append(Problem("O", "", f"shape {O.shape} (expected (A={A}, S={S}, Z))"))
    else:
        _check_table(problems, "O", O, ("a", "s'", "z"), (an, sn, _names_for(model.observations, O.shape[2], "z")),
                     atol)
    g = np.asarray(model.gamma, dtype=np.float64)
    if g.shape != () or not np.isfinite(g) or not (0.0 < float(g) <= 1.0):
        problems.append(Problem("gamma", "", f"discount is {g} (expected a scalar in (0, 1])"))
    b0 = np.asarray(model.b0, dtype=np.float64)
    if b0.shape != (S,) or not np.all(np.isfinite(b0)) or np.any(b0 < 0) or abs(b0.sum() - 1.0) > atol:
        problems.append(Problem("b0", "", f"shape {b0.shape}, sum {b0.sum():.9g} (expected (S={S},) >= 0, sum 1)"))
    return problems


def validate(model: POMDP | MDP | SparsePOMDP, atol: float = DEFAULT_ATOL) -> list[Problem]:
    """Every problem of an (unbatched) model, each with its location. Empty if valid."""
    if isinstance(model, SparsePOMDP):
        return _validate_sparse(model, atol)
    problems: list[Problem] = []
    T = np.asarray(model.T)
    if T.ndim != 3 or T.shape[1] != T.shape[2]:
        problems.append(Problem("T", "", f"shape {T.shape} (expected (A, S, S))"))
        return problems
    A, S, _ = T.shape
    is_pomdp = isinstance(model, POMDP)
    sn = _names_for(model.states, S, "s")
    an = _names_for(model.actions, A, "a")
    for field, names, n in (("states", model.states, S), ("actions", model.actions, A)):
        if names and len(names) != n:
            problems.append(Problem(field, "", f"{len(names)} names for {n} entries"))
        if len(set(names)) != len(names):
            dup = sorted({x for x in names if list(names).count(x) > 1})
            problems.append(Problem(field, "", f"duplicate names {dup}"))
    _check_table(problems, "T", T, ("a", "s", "s'"), (an, sn, sn), atol)
    if is_pomdp:
        O = np.asarray(model.O)
        if O.ndim != 3 or O.shape[:2] != (A, S):
            problems.append(Problem("O", "", f"shape {O.shape} (expected (A={A}, S={S}, Z))"))
        else:
            Z = O.shape[2]
            if model.observations and len(model.observations) != Z:
                problems.append(Problem("observations", "", f"{len(model.observations)} names for {Z} entries"))
            zn = _names_for(model.observations, Z, "z")
            _check_table(problems, "O", O, ("a", "s'", "z"), (an, sn, zn), atol)
    R = np.asarray(model.R)
    if R.shape != (A, S, S):
        problems.append(Problem("R", "", f"shape {R.shape} (expected (A={A}, S={S}, S={S}))"))
    else:
        _check_table(problems, "R", R, ("a", "s", "s'"), (an, sn, sn), atol, stochastic=False)
    g = np.asarray(model.gamma, dtype=np.float64)
    if g.shape != () or not np.isfinite(g) or not (0.0 < float(g) <= 1.0):
        problems.append(Problem("gamma", "", f"discount is {g} (expected a scalar in (0, 1])"))
    b0 = np.asarray(model.b0, dtype=np.float64)
    if b0.shape != (S,):
        problems.append(Problem("b0", "", f"shape {b0.shape} (expected (S={S},))"))
    else:
        if not np.all(np.isfinite(b0)) or np.any(b0 < 0) or abs(b0.sum() - 1.0) > atol:
            problems.append(
                Problem("b0", "", f"not a distribution (min {np.nanmin(b0):g}, sum {b0.sum():.9g}, expected >= 0 and sum 1 ± {atol:g})")
            )
    return problems


_F32_MAX = float(np.finfo(np.float32).max)


def float32_problems(model: POMDP | MDP, margin: float = 16.0) -> list[Problem]:
    """Problems of a valid float64 model that the float32 solvers cannot represent: rewards beyond
    float32's range, a discount below 1 that rounds to 1.0, or values (max |R| / (1 - gamma)) within
    ``margin`` of float32's largest number. None with ``jax_enable_x64`` (the solvers then run in float64)."""
    problems: list[Problem] = []
    if jax.config.jax_enable_x64:
        return problems
    R = np.asarray(model.r if isinstance(model, SparsePOMDP) else model.R, np.float64)
    rmax = float(np.max(np.abs(R))) if R.size else 0.0
    if rmax > _F32_MAX:
        idx = np.unravel_index(int(np.argmax(np.abs(R))), R.shape)
        an = _names_for(model.actions, model.n_actions, "a")
        sn = _names_for(model.states, model.n_states, "s")
        problems.append(Problem("R", _loc(("a", "s", "s'"), (an, sn, sn), idx),
                                f"entry is {R[idx]:g}, beyond float32's range (±{_F32_MAX:.4g}) of the solvers"))
    g = float(np.asarray(model.gamma, np.float64))
    g32 = float(np.float32(g))
    if g < 1.0 and g32 >= 1.0:
        problems.append(Problem("gamma", "", f"discount {g!r} rounds to 1.0 in float32 (the solvers' precision): "
                                             "use at most 0.9999999, or exactly 1"))
    elif g32 < 1.0 and rmax <= _F32_MAX and rmax / (1.0 - g32) * margin > _F32_MAX:
        problems.append(Problem("R", "", f"rewards up to {rmax:g} with discount {g:g} give values up to "
                                         f"{rmax / (1.0 - g32):.3g}, beyond float32's range (±{_F32_MAX:.4g}) "
                                         "of the solvers"))
    return problems


def check(model: POMDP | MDP, atol: float = DEFAULT_ATOL, source: str | None = None):
    """Raise ``ModelError`` listing every problem; return the model if it is valid."""
    problems = validate(model, atol)
    if problems:
        raise ModelError(problems, source or model.name or None)
    return model


def normalise_rows(model: POMDP | MDP, atol: float = DEFAULT_ATOL):
    """Rescale T (and O) rows that are non-negative but do not sum to one.

    Returns ``(model, fixed)`` where ``fixed`` lists ``Problem`` records naming
    every rescaled row. Rows with a negative/NaN entry or summing to zero are not
    touched (``check`` still refuses them).
    """
    fixed: list[Problem] = []
    sn = _names_for(model.states, model.n_states, "s")
    an = _names_for(model.actions, model.n_actions, "a")

    def fix(field, arr, labels):
        arr = np.array(arr, dtype=np.float64, copy=True)
        sums = arr.sum(-1)
        ok = np.all(np.isfinite(arr) & (arr >= 0), axis=-1) & (sums > 0)
        bad = ok & (np.abs(sums - 1.0) > atol)
        for idx in zip(*np.nonzero(bad)):
            fixed.append(Problem(field, _loc(("a", "s" if field == "T" else "s'"), labels, idx),
                                 f"row summed to {sums[idx]:.9g}; rescaled to 1"))
        arr[bad] /= sums[bad][:, None]
        return arr

    kw = {"T": fix("T", model.T, (an, sn))}
    if isinstance(model, POMDP):
        kw["O"] = fix("O", model.O, (an, sn))
    return model.replace(**kw), fixed


# --------------------------------------------------------------------------- batching


def stack(models: Sequence[POMDP | MDP], host: bool = False):
    """Stack models (or other pytrees, e.g. robot policies) of equal shapes and names into one pytree with a
    leading axis. host=True: stack with numpy on the host and give device arrays (one transfer per leaf instead
    of an eager ``jnp.stack`` program per leaf shape to compile)."""
    if not models:
        raise ValueError("stack: no models given")
    first = models[0]
    leaves0, treedef0 = jax.tree_util.tree_flatten(first)
    for i, m in enumerate(models[1:], start=1):
        leaves, treedef = jax.tree_util.tree_flatten(m)
        if treedef != treedef0:
            raise ValueError(f"stack: model {i} ({m.name!r}) has other names or type than model 0 ({first.name!r})")
        for j, (a, b) in enumerate(zip(leaves0, leaves)):
            if np.shape(a) != np.shape(b):
                field = [f.name for f in dataclasses.fields(first)][j]
                raise ValueError(f"stack: model {i} field {field} has shape {np.shape(b)}, model 0 has {np.shape(a)}")
    if host:
        return jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs])), *models)
    xp = jnp if any(isinstance(x, jax.Array) for x in leaves0) else np
    return jax.tree_util.tree_map(lambda *xs: xp.stack(xs), *models)


def unstack(batch: POMDP | MDP) -> list:
    """Inverse of ``stack``: a list of unbatched models."""
    n = batch.batch_shape[0]
    return [jax.tree_util.tree_map(lambda x, i=i: x[i], batch) for i in range(n)]
