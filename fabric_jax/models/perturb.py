"""Random perturbation of a POMDP's T and O rows around a base model (the ABPS library's candidates).

Each stochastic row p (of T[a, s, :] and O[a, s', :]) is replaced by a sample
q ~ Dirichlet(concentration * p) restricted to the support of p:

- entries where p == 0 stay exactly 0;
- rows with a single nonzero entry are returned unchanged;
- rows that are all zero (not stochastic) are returned unchanged;
- within the support, q >= ``min_prob`` / (1 + n * ``min_prob``) > 0: the sample is
  drawn in log space (log-gamma variates, then a masked softmax) and floored at
  ``min_prob`` and renormalised, so small Dirichlet components never underflow to
  exactly 0 and the zero structure is preserved exactly.

E[q] = p and Var[q_i] = p_i (1 - p_i) / (concentration + 1): a large concentration
gives models close to the base. R, b0, gamma and the names are unchanged.

``perturb`` is pure and jittable (``perturb_T`` / ``perturb_O`` are static Python
bools); ``jax.vmap(lambda k: perturb(k, model))(keys)`` returns one stacked POMDP
batch (leading axis = number of keys), and ``perturb_batch`` does that in one call.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import jitcache
from fabric_jax.models.pomdp import POMDP

__all__ = ["perturb", "perturb_batch", "perturb_rows", "DEFAULT_MIN_PROB"]

DEFAULT_MIN_PROB = 1e-6


def perturb_rows(key, rows, concentration=50.0, min_prob: float = DEFAULT_MIN_PROB):
    """Dirichlet(concentration * row) on the row's support, for rows (..., K) -> (..., K).

    ``rows`` non-negative; the last axis is the distribution. Dtype follows ``rows``
    (float32 unless x64 is on). See the module docstring for the guarantees.
    """
    rows = jnp.asarray(rows)
    if not jnp.issubdtype(rows.dtype, jnp.floating):
        rows = rows.astype(jnp.float32)
    dtype = rows.dtype
    support = rows > 0
    n_support = jnp.sum(support, axis=-1, keepdims=True)
    alpha = jnp.where(support, jnp.asarray(concentration, dtype) * rows, 1.0)
    logg = jax.random.loggamma(key, alpha, dtype=dtype)
    logg = jnp.where(support, logg, -jnp.inf)
    # masked softmax; rows without support give all -inf -> guarded below
    m = jnp.max(jnp.where(support, logg, -jnp.inf), axis=-1, keepdims=True)
    m = jnp.where(jnp.isfinite(m), m, 0.0)
    e = jnp.where(support, jnp.exp(logg - m), 0.0)
    q = e / jnp.maximum(jnp.sum(e, axis=-1, keepdims=True), jnp.finfo(dtype).tiny)
    # floor inside the support (underflow guard), renormalise
    q = jnp.where(support, jnp.maximum(q, jnp.asarray(min_prob, dtype)), 0.0)
    q = q / jnp.maximum(jnp.sum(q, axis=-1, keepdims=True), jnp.finfo(dtype).tiny)
    return jnp.where(n_support <= 1, rows, q)


def _check_args(concentration, min_prob) -> None:
    if not isinstance(concentration, jax.core.Tracer):
        c = np.asarray(concentration, dtype=np.float64)
        if not np.all(np.isfinite(c)) or np.any(c <= 0):
            raise ValueError(f"perturb: concentration must be finite and > 0, got {concentration!r}")
    if not (0.0 < float(min_prob) < 1e-2):
        raise ValueError(f"perturb: min_prob must be in (0, 0.01), got {min_prob!r}")


def perturb(key, model: POMDP, concentration=50.0, perturb_T: bool = True, perturb_O: bool = True,
            min_prob: float = DEFAULT_MIN_PROB) -> POMDP:
    """A POMDP whose T and/or O rows are resampled around ``model``'s (see module docstring).

    key: a PRNG key (same key -> same model); model: unbatched POMDP, T (A, S, S), O (A, S, Z);
    concentration: Dirichlet scale (> 0; scalar, may be traced).
    Returns a POMDP with jax array leaves, same shapes, names and R, b0, gamma.
    """
    if not isinstance(model, POMDP):
        raise TypeError(f"perturb: expected a POMDP, got {type(model).__name__}")
    if np.ndim(model.T) != 3 or np.ndim(model.O) != 3:
        raise ValueError(
            f"perturb: expected an unbatched model (T (A,S,S), O (A,S,Z)), got T {np.shape(model.T)}, "
            f"O {np.shape(model.O)}; use jax.vmap over a batch"
        )
    _check_args(concentration, min_prob)
    T, O = _perturb_tables(key, jnp.asarray(model.T), jnp.asarray(model.O), concentration,
                           bool(perturb_T), bool(perturb_O), float(min_prob))
    return model.replace(T=T, O=O, R=jnp.asarray(model.R), gamma=jnp.asarray(model.gamma), b0=jnp.asarray(model.b0))


@functools.partial(jax.jit, static_argnames=("perturb_T", "perturb_O", "min_prob"))
def _perturb_tables(key, T, O, concentration, perturb_T, perturb_O, min_prob):
    """Compiled once per shape (eager gamma sampling is slow); nests inside user jit/vmap."""
    k_t, k_o = jax.random.split(key)
    if perturb_T:
        T = perturb_rows(k_t, T, concentration, min_prob)
    if perturb_O:
        O = perturb_rows(k_o, O, concentration, min_prob)
    return T, O


@jitcache.jit(static_argnames=("n", "perturb_T", "perturb_O", "min_prob"))  # traced programs cached on disk
def _perturb_batch(key, model, concentration, n, perturb_T, perturb_O, min_prob):
    keys = jax.random.split(key, n)
    return jax.vmap(lambda k: perturb(k, model, concentration, perturb_T, perturb_O, min_prob))(keys)


def perturb_batch(key, model: POMDP, n: int, concentration=50.0, perturb_T: bool = True, perturb_O: bool = True,
                  min_prob: float = DEFAULT_MIN_PROB) -> POMDP:
    """``n`` perturbed models as one stacked POMDP (leading axis n), from ``jax.random.split(key, n)``.

    Model i equals ``perturb(jax.random.split(key, n)[i], model, ...)``.
    """
    if int(n) < 1:
        raise ValueError(f"perturb_batch: n must be >= 1, got {n}")
    _check_args(concentration, min_prob)
    model = jax.tree_util.tree_map(jnp.asarray, model)
    return _perturb_batch(key, model, jnp.asarray(concentration, model.T.dtype), int(n), bool(perturb_T),
                          bool(perturb_O), float(min_prob))
