"""Cheap robot policies for simulation tests: valid alpha sets without a solver compile."""

from __future__ import annotations

import jax.numpy as jnp

from fabric_jax.models.library import user_study_apomdp
from fabric_jax.models.pomdp import stack
from fabric_jax.sim import controllers as ctl
from fabric_jax.solvers.policy import Policy


def immediate_reward_policy(model) -> Policy:
    """One alpha vector per action: its immediate expected reward r(a, s) = sum_s' T R."""
    m = model.as_jax()
    r = jnp.sum(m.T * m.R, -1)  # (A, S)
    A = r.shape[0]
    return Policy(alphas=r, actions=jnp.arange(A, dtype=jnp.int32), valid=jnp.ones(A, bool),
                  lower=jnp.float32(0), upper=jnp.float32(0), iterations=jnp.int32(0), converged=jnp.bool_(False))


def controller_library(kinds=(ctl.APOMDP, ctl.REACTIVE, ctl.NONE)):
    """A stacked ``RobotPolicy`` of the user-study A-POMDP under the given controller kinds."""
    m = user_study_apomdp()
    pol = immediate_reward_policy(m)
    return stack([ctl.make_robot_policy(k, m, pol) for k in kinds])
