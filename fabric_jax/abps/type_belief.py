"""The ABPS belief over human types, updated in log space from every step's observation code.

beta_{t+1}(tau) ∝ beta'_t(tau) * prod_l P(sigma_l | tau, pi_l), with
beta'_t = (1 - h) beta_t + h / n_types (the switch-aware "hazard" h: the human
may have been replaced since the last update, so the belief forgets toward
uniform before the evidence comes in). The original multiplied raw
probabilities, which underflows after a few hundred steps; here every product is
a sum of log probabilities, centred per step on the best type (only the
differences between types matter), so 10^4-step tasks stay exact to float32.

Bad codes: an eager call (concrete inputs) refuses codes outside the model's
alphabet with a ValueError naming the step and value. Inside jit/vmap/scan
nothing can be raised, so such steps are left out of the evidence and counted in
``info.n_bad_codes``; validate a batch on the host first with
``observation_model.validate_codes``.

Collapse and its recovery (documented behaviour, reported in ``info``):
a step that is impossible (log P = -inf) under every type carries no
information about the type and is skipped (``info.n_impossible_steps``). If the
posterior is still zero everywhere (or the input belief was NaN / all -inf),
the evidence contradicts every type the belief allowed: the update restarts from
the uniform prior with the same evidence, as if a new human had arrived
(``info.recovery == 1``); if that is zero everywhere too (two steps, each
impossible for a different set of types, rule out every type), the belief is
reset to uniform (``info.recovery == 2``). ``info.recovered`` is recovery > 0.

The formulas (hazard, step likelihoods, update and recoveries) are those of
``fabric_jax.online``, shared with the numpy runtime; this module adds the checks.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import online
from fabric_jax.abps.observation_model import ObservationModel, validate_codes
from fabric_jax.abps.performance import is_traced

__all__ = [
    "BeliefInfo",
    "type_belief_update",
    "uniform_log_belief",
    "apply_hazard",
    "belief_from_prefix",
    "step_log_likelihoods",
]


class BeliefInfo(NamedTuple):
    """What an update did. log_likelihood: [n_types] sum_l log P(sigma_l | tau, pi_l) over used steps."""

    log_likelihood: Any
    n_steps: Any  # int32: steps used as evidence
    n_bad_codes: Any  # int32: masked-in steps with a code outside the alphabet (traced calls only)
    n_impossible_steps: Any  # int32: steps impossible under every type, skipped
    recovered: Any  # bool
    recovery: Any  # int32: 0 none, 1 restarted from uniform with the evidence, 2 reset to uniform


def uniform_log_belief(n_types: int):
    """log(1 / n_types) for every type, [n_types] float32."""
    return jnp.full((n_types,), -np.log(n_types), jnp.float32)


def apply_hazard(log_belief, hazard):
    """Mix toward uniform: log((1 - h) beta + h / n). h in [0, 1]; h = 0 returns beta unchanged."""
    return online.apply_hazard(jnp.asarray(log_belief, jnp.float32), jnp.asarray(hazard, jnp.float32), xp=jnp)


def _is_concrete(*xs) -> bool:
    return not is_traced(*xs)


def _check_host(obs_model, log_belief, policy, codes, mask, hazard):
    n_p, n_t, n_c = obs_model.log_probs.shape
    if jnp.shape(log_belief)[-1:] != (n_t,):
        raise ValueError(
            f"type_belief_update: log_belief has shape {jnp.shape(log_belief)}, the observation "
            f"model has {n_t} types"
        )
    if jnp.ndim(codes) != 1:
        raise ValueError(f"type_belief_update: codes must be [L], got shape {jnp.shape(codes)}")
    if mask is not None and jnp.shape(mask) != jnp.shape(codes):
        raise ValueError(f"type_belief_update: mask shape {jnp.shape(mask)} != codes shape {jnp.shape(codes)}")
    if jnp.ndim(policy) not in (0, 1) or (jnp.ndim(policy) == 1 and jnp.shape(policy) != jnp.shape(codes)):
        raise ValueError(
            f"type_belief_update: policy must be a scalar or [L] like codes {jnp.shape(codes)}, "
            f"got shape {jnp.shape(policy)}"
        )
    if _is_concrete(codes, mask):
        validate_codes(codes, n_c, mask, what="type_belief_update: codes")
    if _is_concrete(policy):
        pol = np.asarray(policy)
        m = np.ones(np.shape(codes), bool) if mask is None or not _is_concrete(mask) else np.asarray(mask, bool)
        pm = np.broadcast_to(pol, m.shape)[m] if pol.ndim else pol
        if np.any((pm < 0) | (pm >= n_p)):
            bad = pm[(pm < 0) | (pm >= n_p)].ravel()[0]
            raise ValueError(f"type_belief_update: policy {int(bad)} outside the model's {n_p} policies")
    if _is_concrete(hazard):
        h = np.asarray(hazard)
        if not np.all((h >= 0) & (h <= 1)):
            raise ValueError(f"type_belief_update: hazard must be in [0, 1], got {h}")


def step_log_likelihoods(obs_model: ObservationModel, policy, codes, mask=None):
    """Per-step log P(code_l | tau, pi_l), [L, n_types], and the usable-step mask [L].

    Out-of-alphabet or masked-out steps are False in the mask (their rows are 0).
    """
    c = jnp.asarray(codes, jnp.int32)
    m = jnp.ones(c.shape, bool) if mask is None else jnp.asarray(mask, bool)
    return online.step_log_likelihoods(obs_model.log_probs, jnp.asarray(policy, jnp.int32), c, m, xp=jnp)


def _update(obs_model, log_belief, policy, codes, mask, hazard):
    u = online.type_belief_update(obs_model.log_probs, log_belief, policy, codes, mask, hazard, xp=jnp)
    recovery = u.recovery.astype(jnp.int32)
    info = BeliefInfo(
        log_likelihood=u.log_likelihood,
        n_steps=u.n_steps.astype(jnp.int32),
        n_bad_codes=u.n_bad_codes.astype(jnp.int32),
        n_impossible_steps=u.n_impossible_steps.astype(jnp.int32),
        recovered=recovery > 0,
        recovery=recovery,
    )
    return u.log_belief, info


_update_jit = jax.jit(_update)


def type_belief_update(obs_model: ObservationModel, log_belief, policy, codes, mask=None, hazard=0.0):
    """Bayes update of the type belief from one task's (or one segment's) observations.

    obs_model: log P(code | tau, pi) [n_policies, n_types, n_codes];
    log_belief: [n_types] natural-log belief (need not be normalised);
    policy: int, or [L] int (the policy active at each step, for within-task switching);
    codes: [L] int; mask: [L] bool (True = real step), default all True;
    hazard: probability in [0, 1] that the human changed since the last update.
    Returns (normalised log_belief [n_types], BeliefInfo). Jittable and vmappable;
    eager calls validate first (see the module docstring).
    """
    _check_host(obs_model, log_belief, policy, codes, mask, hazard)
    codes = jnp.asarray(codes, jnp.int32)
    mask = jnp.ones(codes.shape, bool) if mask is None else jnp.asarray(mask, bool)
    args = (obs_model, jnp.asarray(log_belief, jnp.float32), jnp.asarray(policy, jnp.int32),
            codes, mask, jnp.asarray(hazard, jnp.float32))
    if _is_concrete(*jax.tree_util.tree_leaves(args)):
        return _update_jit(*args)
    return _update(*args)


def belief_from_prefix(obs_model: ObservationModel, log_belief_at_start, policies, codes, mask,
                       n_prefix, hazard=0.0):
    """Belief after the first ``n_prefix`` steps of a task (within-task updating).

    log_belief_at_start: the belief at the start of the task (before its hazard);
    policies: int or [L] (the policy active at each step); codes, mask: [L];
    n_prefix: int (may be traced). Equal to folding the segments in one by one.
    """
    codes = jnp.asarray(codes, jnp.int32)
    mask = jnp.ones(codes.shape, bool) if mask is None else jnp.asarray(mask, bool)
    pre = mask & (jnp.arange(codes.shape[0]) < n_prefix)
    return type_belief_update(obs_model, log_belief_at_start, policies, codes, pre, hazard)
