"""Alpha-vector policies: the output of the point-based solver, the input of rollouts and the runtime.

A policy is a fixed-capacity set of K alpha vectors over S states, each with the
action it recommends; ``valid`` masks the unused slots. Its value at a belief b
is max_k alpha_k · b over the valid slots, and its action is the action of the
maximising vector: one matrix product for a whole batch of beliefs (``fabric_jax.online``'s
lookup, shared with the numpy runtime).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import online

__all__ = ["Policy", "policy_values", "policy_action", "policy_value"]


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
    """Alpha vectors with their actions and the solver's bounds.

    alphas: (..., K, S) float; actions: (..., K) int32; valid: (..., K) bool;
    lower, upper: (...,) bounds on the value at the model's b0;
    iterations: (...,) int32 backups done; converged: (...,) bool (gap within tolerance).
    """

    alphas: Any
    actions: Any
    valid: Any
    lower: Any
    upper: Any
    iterations: Any
    converged: Any
    action_names: tuple[str, ...] = ()

    def replace(self, **kw) -> "Policy":
        return dataclasses.replace(self, **kw)

    @property
    def gap(self):
        return self.upper - self.lower


jax.tree_util.register_dataclass(
    Policy,
    data_fields=["alphas", "actions", "valid", "lower", "upper", "iterations", "converged"],
    meta_fields=["action_names"],
)


def policy_values(policy: Policy, beliefs):
    """Per-vector values, (..., K): alpha_k · b, invalid slots at -1e30. beliefs: (..., S)."""
    return online.policy_values(policy.alphas, policy.valid, beliefs, xp=jnp)


def policy_value(policy: Policy, beliefs):
    """Lower-bound value max_k alpha_k · b, (...,)."""
    return jnp.max(policy_values(policy, beliefs), axis=-1)


def policy_action(policy: Policy, beliefs):
    """Action index of the maximising alpha vector, (...,) int32."""
    a, _, _ = online.policy_lookup(policy.alphas, policy.actions, policy.valid, beliefs, xp=jnp)
    return a.astype(jnp.int32)


def as_numpy(policy: Policy) -> Policy:
    return jax.tree_util.tree_map(np.asarray, policy)
