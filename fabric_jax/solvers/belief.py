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

The formulas are those of ``fabric_jax.online`` (one definition, shared with the
numpy runtime); this module adds the checks and the POMDP interface.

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

from fabric_jax import online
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

DEFAULT_FLOOR = online.DEFAULT_FLOOR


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


def predict(model: POMDP, belief, action):
    """Predicted next-state belief sum_s b(s) T[a, s, :], (..., S); belief (..., S), action (...)."""
    _check_model(model, "predict")
    _check_belief(belief, model.n_states, "predict")
    _check_index(action, model.n_actions, "predict", "action")
    return online.predict(_float(model.T), _float(belief), jnp.asarray(action), xp=jnp)


def obs_probs(model: POMDP, belief, action):
    """P(z | b, a) for every z, (..., Z): pred @ O[a]. Sums to 1 over z for a stochastic model."""
    pred = predict(model, belief, action)
    O = _float(model.O)
    Oa = O[jnp.clip(jnp.asarray(action), 0, model.n_actions - 1)]  # (..., S, Z)
    return jnp.einsum("...s,...sz->...z", pred, Oa)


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
    out = online.belief_update(T, _float(model.O), _float(model.b0), _float(belief), jnp.asarray(action),
                               jnp.asarray(obs), floor=jnp.asarray(floor, T.dtype), xp=jnp)
    return BeliefUpdate(*out)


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
    out = online.log_belief_update(T, _float(model.O), _float(model.b0), _float(log_belief), jnp.asarray(action),
                                   jnp.asarray(obs), floor=jnp.asarray(floor, T.dtype), xp=jnp)
    return LogBeliefUpdate(*out)
