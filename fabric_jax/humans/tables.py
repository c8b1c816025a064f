"""The trait tables shipped with fabric_jax and the trait blend.

``data/trait_tables.json`` (schema in ``gen_tables``) holds the eight single-trait
human MDPs of the reference: ``average`` and, per trait, the extreme at trait value 0
and at 1 (``spec.TRAIT_EXTREMES``; attention's "1" extreme is ``average``).

The blend (``blend``), for traits ``x`` in ``[0, 1]^4``:

- Per trait ``i``, the trait's table ``X_i = (1 - x_i) L_i + x_i H_i`` (convex combination
  of its two extremes; for rows the trait does not govern, ``L_i = H_i = average``).
- Transitions: each row ``(a, s)`` is the normalised product of the average row and every
  trait's likelihood ratio, ``T ∝ avg * prod_i (X_i / avg)`` (ratio 1 where ``avg == 0``).
  A row governed by one trait only is exactly ``X_i`` (a convex combination), so a corner
  reproduces that trait's extreme row exactly; a row no trait governs is ``avg``. Eight
  rows are governed by two traits (stamina and attention share 7 look-around/idle rows,
  expertise and attention share graspAttempt/Evaluating): they combine both traits'
  effects multiplicatively (a product of experts), which keeps every row a distribution
  (the additive alternative, ``avg + sum_i (X_i - avg)``, goes negative at 8 corners).
  Attention's high extreme *is* the average, so at every attentive corner each shared row
  is exactly the other trait's extreme row; only distracted corners mix two extremes.
- Rewards (``R[a, s']``) add the traits' offsets: ``R = avg + sum_i (X_i - avg)``.
  Single-trait entries are exact at the corners; shared entries add both offsets.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from fabric_jax import struct
from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES, TRAIT_EXTREMES, TRAITS, A, S

__all__ = ["TraitBasis", "TableError", "load_tables", "trait_basis", "blend", "blend_numpy",
           "governed_rows", "DATA_FILE", "SCHEMA"]

SCHEMA = "fabric_jax.humans.trait_tables/1"
DATA_FILE = Path(__file__).with_name("data") / "trait_tables.json"


class TableError(ValueError):
    """The shipped (or a user-given) trait-table file is malformed; the message names file and field."""


@struct.dataclass
class TraitBasis:
    """Blend basis. avg_T: (A, S, S); lo_T, hi_T: (4, A, S, S); avg_R: (A, S); lo_R, hi_R: (4, A, S);
    gamma: (); b0: (S,). Trait axis in ``spec.TRAITS`` order."""

    avg_T: Any  # (A, S, S) float32
    lo_T: Any  # (4, A, S, S) float32
    hi_T: Any  # (4, A, S, S) float32
    avg_R: Any  # (A, S) float32
    lo_R: Any  # (4, A, S) float32
    hi_R: Any  # (4, A, S) float32
    gamma: Any  # () float32
    b0: Any  # (S,) float32


def _err(path, field, msg):
    return TableError(f"{path}: {field}: {msg}")


def _array(path, field, value, shape):
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise _err(path, field, f"not a numeric array ({e})") from None
    if arr.shape != shape:
        raise _err(path, field, f"shape {arr.shape}, expected {shape}")
    bad = np.argwhere(~np.isfinite(arr))
    if len(bad):
        raise _err(path, field, f"entry {tuple(bad[0])} is {arr[tuple(bad[0])]} (expected a finite number)")
    return arr


def _check_T(path, name, T, atol=1e-6):
    neg = np.argwhere(T < 0)
    if len(neg):
        a, s, t = neg[0]
        raise _err(path, f"tables.{name}.T", f"row (a={HUMAN_ACTIONS[a]}, s={HUMAN_STATES[s]}) entry "
                                             f"{HUMAN_STATES[t]} is {T[a, s, t]:g} (expected >= 0)")
    sums = T.sum(-1)
    bad = np.argwhere(np.abs(sums - 1) > atol)
    if len(bad):
        a, s = bad[0]
        raise _err(path, f"tables.{name}.T", f"row (a={HUMAN_ACTIONS[a]}, s={HUMAN_STATES[s]}) sums to "
                                             f"{sums[a, s]:.9g} (expected 1 ± {atol:g})")


def load_tables(path=DATA_FILE) -> dict:
    """Read and validate a trait-table JSON file -> ``{"gamma", "b0", "T": {name: (A,S,S)}, "R": {name: (A,S)}}``."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise TableError(f"{path}: cannot read trait tables ({e})") from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise _err(path, "schema", f"{doc.get('schema') if isinstance(doc, dict) else doc!r} (expected {SCHEMA!r})")
    if tuple(doc.get("states", ())) != HUMAN_STATES:
        raise _err(path, "states", f"{doc.get('states')} (expected {list(HUMAN_STATES)})")
    if tuple(doc.get("actions", ())) != HUMAN_ACTIONS:
        raise _err(path, "actions", f"{doc.get('actions')} (expected {list(HUMAN_ACTIONS)})")
    gamma = float(_array(path, "gamma", doc.get("gamma"), ()))
    if not 0 < gamma <= 1:
        raise _err(path, "gamma", f"{gamma} (expected in (0, 1])")
    b0 = _array(path, "b0", doc.get("b0"), (S,))
    tabs = doc.get("tables")
    if not isinstance(tabs, dict):
        raise _err(path, "tables", "missing or not an object")
    need = {"average"} | {n for pair in TRAIT_EXTREMES.values() for n in pair}
    missing = sorted(need - set(tabs))
    if missing:
        raise _err(path, "tables", f"missing tables {missing}")
    out = {"gamma": gamma, "b0": b0, "T": {}, "R": {}}
    for name in sorted(need):
        t = tabs[name]
        T = _array(path, f"tables.{name}.T", t.get("T"), (A, S, S))
        _check_T(path, name, T)
        out["T"][name] = T
        out["R"][name] = _array(path, f"tables.{name}.R", t.get("R"), (A, S))
    return out


@lru_cache(maxsize=4)
def _basis_np(path: str):
    tabs = load_tables(path)
    lo = [TRAIT_EXTREMES[t][0] for t in TRAITS]
    hi = [TRAIT_EXTREMES[t][1] for t in TRAITS]
    avg_T = tabs["T"]["average"]
    for name, T in tabs["T"].items():
        if np.any((avg_T == 0) & (T > 0)):
            a, s, t = np.argwhere((avg_T == 0) & (T > 0))[0]
            raise _err(path, f"tables.{name}.T", f"entry (a={HUMAN_ACTIONS[a]}, s={HUMAN_STATES[s]}, "
                                                 f"s'={HUMAN_STATES[t]}) > 0 where average is 0 (the blend cannot reach it)")
    return dict(
        avg_T=avg_T, lo_T=np.stack([tabs["T"][n] for n in lo]), hi_T=np.stack([tabs["T"][n] for n in hi]),
        avg_R=tabs["R"]["average"], lo_R=np.stack([tabs["R"][n] for n in lo]),
        hi_R=np.stack([tabs["R"][n] for n in hi]), gamma=np.float64(tabs["gamma"]), b0=tabs["b0"],
    )


def trait_basis(path=DATA_FILE, dtype=jnp.float32) -> TraitBasis:
    """The blend basis from the shipped tables (or another file of the same schema), as jax arrays."""
    d = _basis_np(str(path))
    return TraitBasis(**{k: jnp.asarray(v, dtype) for k, v in d.items()})


def governed_rows(path=DATA_FILE) -> dict[str, list[tuple[str, str]]]:
    """Per trait, the (action, state) rows whose transition its two extremes change from average."""
    d = _basis_np(str(path))
    out = {}
    for i, t in enumerate(TRAITS):
        diff = (np.abs(d["lo_T"][i] - d["avg_T"]).sum(-1) + np.abs(d["hi_T"][i] - d["avg_T"]).sum(-1)) > 0
        out[t] = [(HUMAN_ACTIONS[a], HUMAN_STATES[s]) for a, s in zip(*np.nonzero(diff))]
    return out


def _blend(xp, basis, x):
    x = xp.asarray(x)
    w = x[:, None, None, None]
    X_T = (1 - w) * basis.lo_T + w * basis.hi_T  # (4, A, S, S)
    avg = basis.avg_T
    pos = avg > 0
    ratio = xp.where(pos, X_T / xp.where(pos, avg, 1), 1.0)
    T = avg * xp.prod(ratio, axis=0)
    T = T / xp.sum(T, axis=-1, keepdims=True)
    wr = x[:, None, None]
    X_R = (1 - wr) * basis.lo_R + wr * basis.hi_R
    R = basis.avg_R + xp.sum(X_R - basis.avg_R, axis=0)
    return T, R


def blend(basis: TraitBasis, x):
    """Blended tables for traits ``x`` (4,) in [0, 1]: ``(T (A, S, S), R (A, S'))``. Pure jax, vmappable."""
    return _blend(jnp, basis, x)


def blend_numpy(x, path=DATA_FILE):
    """float64 numpy version of ``blend`` (for references and tests)."""
    d = _basis_np(str(path))
    return _blend(np, TraitBasis(**d), np.asarray(x, np.float64))
