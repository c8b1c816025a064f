"""Bayes filter over the states of a POMDP: prediction, guarded update, log-space variant.

Conventions of ``fabric_jax.models.pomdp``: T[a, s, s'], O[a, s', z] (z emitted by
the next state). For belief b, action a and observation z:

    pred(s')   = sum_s b(s) T[a, s, s']                 (``predict``)
    P(z|b,a)   = sum_s' pred(s') O[a, s', z]
    b'(s')     = pred(s') O[a, s', z] / P(z|b,a)

The posterior is computed in log space (log pred + log O, normalised with
logsumexp), so products of small probabilities never underflow; it is then
renormalised in linear space.

Recovery (``recovered=True``), never NaN:

1. The input belief is not usable (non-finite, negative mass only, or sums to 0):
   it is replaced by the model's b0 before predicting.
2. P(z|b,a) == 0 exactly (z impossible from every state the prediction reaches),
   but some state can emit z under a: the predicted belief is smoothed,
   pred_eps = (1 - floor) pred + floor / S, and the update is done with pred_eps.
   Since every state that can emit z had pred = 0, the posterior is proportional
   to O[a, :, z] (to first order in floor): the states that explain z.
3. No state can emit z under a (O[a, :, z] == 0 for all s'): the observation is
   ignored, the posterior is the predicted belief.

In cases 2 and 3 ``prob_obs`` is 0 (the model's probability of z, unsmoothed).

Shapes: the model is unbatched (T (A, S, S)); belief (..., S), action (...) and
obs (...) broadcast against each other. For a batch of models use ``jax.vmap``
(e.g. ``jax.vmap(belief_update, in_axes=(0, 0, None, None))``). All functions
are pure and jittable. Concrete out-of-range actions/observations raise; under
jit they cannot be checked and are clamped to the valid range.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax.models.pomdp import POMDP

__all__ = [
    "BeliefUpdate",
    "LogBeliefUpdate",
    "predict",
    "obs_probs",
    "belief_update",
    "log_belief_update",
    "DEFAULT_FLOOR",
]

DEFAULT_FLOOR = 1e-6


class BeliefUpdate(NamedTuple):
    """belief: (..., S) posterior; prob_obs: (...,) P(z|b,a); recovered: (...,) bool (a recovery rule fired)."""

    belief: Any
    prob_obs: Any
    recovered: Any


class LogBeliefUpdate(NamedTuple):
    """log_belief: (..., S) log posterior (-inf for impossible states); log_prob_obs: (...,); recovered: (...,) bool."""

    log_belief: Any
    log_prob_obs: Any
    recovered: Any


# --------------------------------------------------------------------------- checks


def _check_model(model: POMDP, fn: str) -> None:
    if not isinstance(model, POMDP):
        raise TypeError(f"{fn}: expected a POMDP, got {type(model).__name__}")
    if np.ndim(model.T) != 3 or np.ndim(model.O) != 3:
        raise ValueError(
            f"{fn}: expected an unbatched model (T (A,S,S), O (A,S,Z)), got T {np.shape(model.T)}, "
            f"O {np.shape(model.O)}; map over a batch of models with jax.vmap"
        )


def _check_index(x, n: int, fn: str, what: str) -> None:
    if isinstance(x, jax.core.Tracer):
        return
    arr = np.asarray(x)
    if not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{fn}: {what} must be an integer index, got dtype {arr.dtype}")
    bad = (arr < 0) | (arr >= n)
    if np.any(bad):
        raise ValueError(f"{fn}: {what} {int(arr[bad].ravel()[0])} out of range [0, {n})")


def _check_belief(b, S: int, fn: str, what: str = "belief") -> None:
    if np.ndim(b) < 1 or np.shape(b)[-1] != S:
        raise ValueError(f"{fn}: {what} must have shape (..., S={S}), got {np.shape(b)}")


def _float(x):
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


# --------------------------------------------------------------------------- core


def _usable_belief(b, b0):
    """Normalised belief; unusable rows replaced by b0. Returns (belief, replaced)."""
    b = jnp.where(jnp.isfinite(b), jnp.maximum(b, 0.0), 0.0)
    total = jnp.sum(b, axis=-1, keepdims=True)
    bad = ~(total > 0) | ~jnp.all(jnp.isfinite(b), axis=-1, keepdims=True)
    b = jnp.where(bad, b0, b / jnp.where(bad, 1.0, total))
    return b, bad[..., 0]


def predict(model: POMDP, belief, action):
    """Predicted next-state belief sum_s b(s) T[a, s, :], (..., S); belief (..., S), action (...)."""
    _check_model(model, "predict")
    _check_belief(belief, model.n_states, "predict")
    _check_index(action, model.n_actions, "predict", "action")
    T = _float(model.T)
    Ta = T[jnp.clip(jnp.asarray(action), 0, model.n_actions - 1)]  # (..., S, S)
    return jnp.einsum("...s,...st->...t", _float(belief).astype(T.dtype), Ta)


def obs_probs(model: POMDP, belief, action):
    """P(z | b, a) for every z, (..., Z): pred @ O[a]. Sums to 1 over z for a stochastic model."""
    pred = predict(model, belief, action)
    O = _float(model.O)
    Oa = O[jnp.clip(jnp.asarray(action), 0, model.n_actions - 1)]  # (..., S, Z)
    return jnp.einsum("...s,...sz->...z", pred, Oa)


def _update_from_pred(pred, lik, floor):
    """Guarded posterior from a predicted belief (..., S) and likelihood column (..., S)."""
    dtype = pred.dtype
    S = pred.shape[-1]
    log_joint = jnp.log(pred) + jnp.log(lik)  # -inf where either is 0; no NaN (both >= 0)
    lse = jax.nn.logsumexp(log_joint, axis=-1, keepdims=True)
    ok = jnp.isfinite(lse)
    post = jnp.exp(log_joint - jnp.where(ok, lse, 0.0))
    post = post / jnp.maximum(jnp.sum(post, axis=-1, keepdims=True), jnp.finfo(dtype).tiny)
    # recovery 2: smoothed prediction
    smoothed = lik * ((1.0 - floor) * pred + floor / S)
    s_tot = jnp.sum(smoothed, axis=-1, keepdims=True)
    can_emit = s_tot > 0
    rec = smoothed / jnp.where(can_emit, s_tot, 1.0)
    # recovery 3: ignore the observation
    rec = jnp.where(can_emit, rec, pred)
    post = jnp.where(ok, post, rec)
    log_p = jnp.where(ok, lse, -jnp.inf)[..., 0]
    return post, log_p, ~ok[..., 0]


def _column(model: POMDP, action, obs):
    O = _float(model.O)
    a = jnp.clip(jnp.asarray(action), 0, model.n_actions - 1)
    z = jnp.clip(jnp.asarray(obs), 0, model.n_obs - 1)
    a, z = jnp.broadcast_arrays(a, z)
    return O[a, :, z]  # (..., S)


def belief_update(model: POMDP, belief, action, obs, *, floor: float = DEFAULT_FLOOR) -> BeliefUpdate:
    """Posterior belief after taking ``action`` and observing ``obs`` (guarded Bayes filter).

    model: unbatched POMDP; belief (..., S); action, obs: int (...), broadcast with belief.
    floor: smoothing weight of recovery rule 2 (see module docstring), in (0, 1).
    Returns BeliefUpdate(belief (..., S), prob_obs (...,), recovered (...,) bool).
    """
    _check_model(model, "belief_update")
    _check_belief(belief, model.n_states, "belief_update")
    _check_index(action, model.n_actions, "belief_update", "action")
    _check_index(obs, model.n_obs, "belief_update", "observation")
    T = _float(model.T)
    b, replaced = _usable_belief(_float(belief).astype(T.dtype), _float(model.b0).astype(T.dtype))
    pred = predict(model, b, action)
    pred = pred / jnp.maximum(jnp.sum(pred, axis=-1, keepdims=True), jnp.finfo(T.dtype).tiny)
    lik = _column(model, action, obs).astype(T.dtype)
    pred, lik = jnp.broadcast_arrays(pred, lik)
    post, log_p, rec = _update_from_pred(pred, lik, jnp.asarray(floor, T.dtype))
    recovered = rec | jnp.broadcast_to(replaced, rec.shape)
    return BeliefUpdate(belief=post, prob_obs=jnp.exp(log_p), recovered=recovered)


def log_belief_update(model: POMDP, log_belief, action, obs, *, floor: float = DEFAULT_FLOOR) -> LogBeliefUpdate:
    """The update on log beliefs: log_belief (..., S) -> LogBeliefUpdate(log posterior, log P(z|b,a), recovered).

    Prediction is done with logsumexp over log T, so beliefs with very small
    entries (below float range in linear space) are propagated exactly. Same
    recovery rules as ``belief_update``; an all -inf / NaN log belief is replaced by log b0.
    """
    _check_model(model, "log_belief_update")
    _check_belief(log_belief, model.n_states, "log_belief_update", "log_belief")
    _check_index(action, model.n_actions, "log_belief_update", "action")
    _check_index(obs, model.n_obs, "log_belief_update", "observation")
    T = _float(model.T)
    dtype = T.dtype
    lb = _float(log_belief).astype(dtype)
    lb = jnp.where(jnp.isnan(lb), -jnp.inf, lb)
    norm = jax.nn.logsumexp(lb, axis=-1, keepdims=True)
    bad = ~jnp.isfinite(norm)
    log_b0 = jnp.log(_float(model.b0).astype(dtype))
    lb = jnp.where(bad, log_b0, lb - jnp.where(bad, 0.0, norm))
    a = jnp.clip(jnp.asarray(action), 0, model.n_actions - 1)
    logTa = jnp.log(T[a])  # (..., S, S)
    log_pred = jax.nn.logsumexp(lb[..., :, None] + logTa, axis=-2)  # (..., S)
    log_lik = jnp.log(_column(model, action, obs).astype(dtype))
    log_pred, log_lik = jnp.broadcast_arrays(log_pred, log_lik)
    log_joint = log_pred + log_lik
    lse = jax.nn.logsumexp(log_joint, axis=-1, keepdims=True)
    ok = jnp.isfinite(lse)
    log_post = log_joint - jnp.where(ok, lse, 0.0)
    # recoveries in linear space (the prediction is normalised there; exp is safe after max-shift)
    pm = jnp.max(log_pred, axis=-1, keepdims=True)
    pred = jnp.exp(log_pred - jnp.where(jnp.isfinite(pm), pm, 0.0))
    pred = pred / jnp.maximum(jnp.sum(pred, axis=-1, keepdims=True), jnp.finfo(dtype).tiny)
    rec_post, _, _ = _update_from_pred(pred, jnp.exp(log_lik), jnp.asarray(floor, dtype))
    log_post = jnp.where(ok, log_post, jnp.log(rec_post))
    recovered = ~ok[..., 0] | jnp.broadcast_to(bad[..., 0], ok.shape[:-1])
    return LogBeliefUpdate(log_belief=log_post, log_prob_obs=jnp.where(ok, lse, -jnp.inf)[..., 0], recovered=recovered)
