"""Alpha-vector policies: the output of the point-based solver, the input of rollouts and the runtime.

A policy is a fixed-capacity set of K alpha vectors over S states, each with the
action it recommends; ``valid`` masks the unused slots. Its value at a belief b
is max_k alpha_k · b over the valid slots, and its action is the action of the
maximising vector: one matrix product for a whole batch of beliefs (``fabric_jax.online``'s
lookup, shared with the numpy runtime).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import online, struct

__all__ = ["Policy", "policy_values", "policy_action", "policy_value"]


@struct.dataclass
class Policy:
    """Alpha vectors with their actions and the solver's bounds (leading batch axes allowed).

    ``valid`` masks the unused slots; ``lower``/``upper`` bound the value at the model's b0;
    ``converged`` says the gap is within the solver's tolerance.
    """

    alphas: Any      # (..., K, S) float: one alpha vector (value per state) per slot
    actions: Any     # (..., K) int32: action recommended by each vector
    valid: Any       # (..., K) bool: slot in use
    lower: Any       # (...,) float: lower bound on the value at b0
    upper: Any       # (...,) float: upper bound on the value at b0
    iterations: Any  # (...,) int32: backups done
    converged: Any   # (...,) bool: upper - lower within tolerance
    action_names: tuple[str, ...] = struct.static_field(default=())  # (A,) names, metadata

    @property
    def gap(self):
        """upper - lower, (...,)."""
        return self.upper - self.lower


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
