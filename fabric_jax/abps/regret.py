"""Regret of a task: the utility of the best library policy for the true type minus the utility obtained.

Two flavours:

- ``regret(model, true_type, chosen_policy, obtained=None)``: from a performance
  model (or a mean-utility table ``[n_types, n_policies]``, the model's axis
  order). Without ``obtained`` it is the expected regret
  max_pi mu[tau*, pi] - mu[tau*, chosen]  (>= 0); with ``obtained`` (the realised
  utility of the task) it is max_pi mu[tau*, pi] - obtained (may be negative).
- ``regret_from_rollouts(utilities, true_type, chosen_policy, task)``: with common
  random numbers, every policy's utility on the same task,
  utilities ``[n_policies, n_types, n_tasks]`` (the rollouts' order):
  max_pi U[pi, tau*, task] - U[chosen, tau*, task]  (>= 0).

All jittable and vmappable over (true_type, chosen_policy, ...).
"""

from __future__ import annotations

import jax.numpy as jnp

from fabric_jax.abps.performance import PerformanceModel

__all__ = ["oracle_policy", "regret", "regret_from_rollouts"]


def _means(model):
    if isinstance(model, PerformanceModel):
        return model.mu
    mu = jnp.asarray(model, jnp.float32)
    if mu.ndim != 2:
        raise ValueError(f"regret: a mean-utility table must be [n_types, n_policies], got shape {mu.shape}")
    return mu


def oracle_policy(model, true_type):
    """argmax_pi E[U | true_type, pi], int32."""
    return jnp.argmax(_means(model)[true_type], axis=-1).astype(jnp.int32)


def regret(model, true_type, chosen_policy, obtained=None):
    """Oracle utility minus obtained (expected if ``obtained`` is None), float32."""
    mu = _means(model)
    best = mu[true_type].max(-1)
    got = mu[true_type, chosen_policy] if obtained is None else jnp.asarray(obtained, jnp.float32)
    return best - got


def regret_from_rollouts(utilities, true_type, chosen_policy, task):
    """max_pi U[pi, true_type, task] - U[chosen_policy, true_type, task]; utilities [n_policies, n_types, n_tasks]."""
    u = jnp.asarray(utilities, jnp.float32)
    if u.ndim != 3:
        raise ValueError(
            f"regret_from_rollouts: utilities must be [n_policies, n_types, n_tasks], got shape {u.shape}"
        )
    col = u[:, true_type, task]
    return col.max(0) - u[chosen_policy, true_type, task]
