"""Robot controllers for rollouts: the A-POMDP policy, the reactive baseline, and no robot.

All three share one pytree (``RobotPolicy``) so a library mixing them stacks into one
batch and a rollout vmaps over it; ``kind`` picks the controller per entry:

- ``APOMDP`` (0): belief over the A-POMDP's states, updated from (action, observation
  class) each step; action = the alpha vector maximising alpha · belief.
- ``REACTIVE`` (1): the MDP baseline's deterministic triggers, without anticipation:
  the human "needs help" when no cube was placed within ``reactive_time_limit`` seconds,
  the human is not detected, or the last subtask failed; then the robot takes over
  (grasp). A warning is answered by cancel. Otherwise idle.
- ``NONE`` (2): the human works alone; the robot always idles.

Robot actions are in the A-POMDP's order: idle, grasp, cancel, point, graspPlanning.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from fabric_jax import struct
from fabric_jax.models.pomdp import POMDP
from fabric_jax.solvers.belief import belief_update
from fabric_jax.solvers.policy import Policy, policy_action

__all__ = ["APOMDP", "REACTIVE", "NONE", "RobotPolicy", "RobotState", "make_robot_policy",
           "robot_reset", "robot_act", "robot_observe", "IDLE", "GRASP", "CANCEL", "POINT", "GRASP_PLANNING"]

APOMDP, REACTIVE, NONE = 0, 1, 2
IDLE, GRASP, CANCEL, POINT, GRASP_PLANNING = 0, 1, 2, 3, 4


@struct.dataclass
class RobotPolicy:
    """One robot policy (stack them for a library: every field gains a leading axis n_policies)."""

    kind: Any  # () int32: APOMDP, REACTIVE or NONE
    model: POMDP  # the policy's own A-POMDP
    policy: Policy  # its alpha vectors
    reactive_time_limit: Any  # () float32 seconds


@struct.dataclass
class RobotState:
    """The robot controller's state between decision steps."""

    belief: Any  # (S,) float32
    since_place: Any  # () float32 seconds since the last placement
    last_failed: Any  # () bool
    recovered: Any  # () int32 number of zero-probability observations recovered


def make_robot_policy(kind: int, model: POMDP, policy: Policy, reactive_time_limit: float = 8.0) -> RobotPolicy:
    """One library entry; reactive/none entries still carry a (base) model and policy for shape."""
    return RobotPolicy(kind=jnp.asarray(kind, jnp.int32), model=model.as_jax(),
                       policy=jax.tree_util.tree_map(jnp.asarray, policy),
                       reactive_time_limit=jnp.asarray(reactive_time_limit, jnp.float32))


def robot_reset(rp: RobotPolicy) -> RobotState:
    """State at the start of a subtask: belief b0 of the policy's model."""
    return RobotState(belief=rp.model.b0.astype(jnp.float32), since_place=jnp.float32(0.0),
                      last_failed=jnp.bool_(False), recovered=jnp.int32(0))


def robot_act(rp: RobotPolicy, rs: RobotState, warning_seen, human_detected):
    """The robot's action, () int32. warning_seen/human_detected: the last recognised observables."""
    a_pomdp = policy_action(rp.policy, rs.belief)
    needs_help = (rs.since_place > rp.reactive_time_limit) | (~human_detected) | rs.last_failed
    a_react = jnp.where(warning_seen, CANCEL, jnp.where(needs_help, GRASP, IDLE))
    return jnp.select([rp.kind == APOMDP, rp.kind == REACTIVE], [a_pomdp, a_react], IDLE).astype(jnp.int32)


def robot_observe(rp: RobotPolicy, rs: RobotState, action, obs_class, duration, placed, failed) -> RobotState:
    """Belief update from the step's (action, observation class) and the reactive timers."""
    upd = belief_update(rp.model, rs.belief, action, obs_class)
    since = jnp.where(placed | failed, 0.0, rs.since_place + duration)
    return RobotState(belief=upd.belief.astype(jnp.float32), since_place=since.astype(jnp.float32),
                      last_failed=jnp.asarray(failed), recovered=rs.recovered + upd.recovered.astype(jnp.int32))
