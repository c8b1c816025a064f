"""Robot controllers for rollouts: the A-POMDP policy, the reactive baseline, and no robot.

All three share one pytree (``RobotPolicy``) so a library mixing them stacks into one
batch and a rollout vmaps over it; ``kind`` picks the controller per entry:

- ``APOMDP`` (0): belief over the A-POMDP's states, updated from (action, observation
  class) each step; action = the alpha vector maximising alpha · belief.
- ``REACTIVE`` (1): the MDP baseline, without anticipation, by one of two rule sets
  (``RobotPolicy.reactive_rules``):

  * ``TRIGGERS`` (0): deterministic triggers read afresh each step: the human "needs help" when
    no cube was placed within ``reactive_time_limit`` seconds, the human is not detected, or the
    last subtask failed; then the robot takes over (grasp). A warning is answered by cancel.
    Otherwise idle.
  * ``OBSERVATION_AGENT`` (1): the original simulator's reactive robot (its ObservationAgent's
    observation-to-MDP-state map, cangorur/human_robot_collaboration), a state that persists
    between steps: TaskHuman (idle), HumanNeedsHelp (grasp) or WarningReceived (cancel). After
    each step, in this order: not HumanNeedsHelp and ``reactive_time_limit`` seconds (the
    original's 15) without a placement -> HumanNeedsHelp; not HumanNeedsHelp and a grasp
    attempt seen at an earlier step with nothing placed since -> HumanNeedsHelp (the attempt is
    then forgotten); else by the recognised observables: a warning -> WarningReceived, a grasp
    attempt of a detected human -> TaskHuman (the attempt remembered), the human not detected
    and not acting -> HumanNeedsHelp, anything else keeps the state.
- ``NONE`` (2): the human works alone; the robot always idles.

Robot actions are in the A-POMDP's order: idle, grasp, cancel, point, graspPlanning.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import struct
from fabric_jax.models.pomdp import POMDP
from fabric_jax.solvers.belief import belief_update
from fabric_jax.solvers.policy import Policy, policy_action

__all__ = ["APOMDP", "REACTIVE", "NONE", "RobotPolicy", "RobotState", "make_robot_policy",
           "robot_reset", "robot_act", "robot_observe", "IDLE", "GRASP", "CANCEL", "POINT", "GRASP_PLANNING",
           "TRIGGERS", "OBSERVATION_AGENT", "REACTIVE_RULES", "reactive_rules_id"]

APOMDP, REACTIVE, NONE = 0, 1, 2
IDLE, GRASP, CANCEL, POINT, GRASP_PLANNING = 0, 1, 2, 3, 4
TRIGGERS, OBSERVATION_AGENT = 0, 1
REACTIVE_RULES = ("triggers", "observation_agent")  # names of the reactive rule sets, by id
_TASK_HUMAN, _NEEDS_HELP, _WARNED = 0, 1, 2  # the observation agent's reactive MDP states


def reactive_rules_id(rules) -> int:
    """The id of a reactive rule set given by name (``REACTIVE_RULES``) or id; a clear error otherwise."""
    if isinstance(rules, str) and rules in REACTIVE_RULES:
        return REACTIVE_RULES.index(rules)
    if not isinstance(rules, (str, bool, np.bool_)) and int(rules) in (TRIGGERS, OBSERVATION_AGENT):
        return int(rules)
    raise ValueError(f"reactive_rules: unknown {rules!r} (expected one of {', '.join(REACTIVE_RULES)})")


@struct.dataclass
class RobotPolicy:
    """One robot policy (stack them for a library: every field gains a leading axis n_policies)."""

    kind: Any  # () int32: APOMDP, REACTIVE or NONE
    model: POMDP  # the policy's own A-POMDP
    policy: Policy  # its alpha vectors
    reactive_time_limit: Any  # () float32 seconds
    reactive_rules: Any  # () int32: TRIGGERS or OBSERVATION_AGENT (read by reactive entries)


@struct.dataclass
class RobotState:
    """The robot controller's state between decision steps."""

    belief: Any  # (S,) float32
    since_place: Any  # () float32 seconds since the last placement
    last_failed: Any  # () bool
    recovered: Any  # () int32 number of zero-probability observations recovered
    react: Any  # () int32 the observation agent's reactive state (TaskHuman 0, HumanNeedsHelp 1, Warned 2)
    attempted: Any  # () bool: a grasp attempt seen and nothing placed since (observation agent)


def make_robot_policy(kind: int, model: POMDP, policy: Policy, reactive_time_limit: float = 8.0,
                      reactive_rules=TRIGGERS) -> RobotPolicy:
    """One library entry; reactive/none entries still carry a (base) model and policy for shape.
    reactive_rules: ``TRIGGERS`` / ``OBSERVATION_AGENT`` (or their names, ``REACTIVE_RULES``)."""
    rules = reactive_rules if isinstance(reactive_rules, jax.Array) else reactive_rules_id(reactive_rules)
    return RobotPolicy(kind=jnp.asarray(kind, jnp.int32), model=model.as_jax(),
                       policy=jax.tree_util.tree_map(jnp.asarray, policy),
                       reactive_time_limit=jnp.asarray(reactive_time_limit, jnp.float32),
                       reactive_rules=jnp.asarray(rules, jnp.int32))


def robot_reset(rp: RobotPolicy) -> RobotState:
    """State at the start of a subtask: belief b0 of the policy's model, the reactive state TaskHuman."""
    return RobotState(belief=rp.model.b0.astype(jnp.float32), since_place=jnp.float32(0.0),
                      last_failed=jnp.bool_(False), recovered=jnp.int32(0), react=jnp.int32(_TASK_HUMAN),
                      attempted=jnp.bool_(False))


def robot_act(rp: RobotPolicy, rs: RobotState, warning_seen, human_detected):
    """The robot's action, () int32. warning_seen/human_detected: the last recognised observables."""
    a_pomdp = policy_action(rp.policy, rs.belief)
    needs_help = (rs.since_place > rp.reactive_time_limit) | (~human_detected) | rs.last_failed
    a_trig = jnp.where(warning_seen, CANCEL, jnp.where(needs_help, GRASP, IDLE))
    a_agent = jnp.select([rs.react == _NEEDS_HELP, rs.react == _WARNED], [GRASP, CANCEL], IDLE)
    a_react = jnp.where(rp.reactive_rules == OBSERVATION_AGENT, a_agent, a_trig)
    return jnp.select([rp.kind == APOMDP, rp.kind == REACTIVE], [a_pomdp, a_react], IDLE).astype(jnp.int32)


def robot_observe(rp: RobotPolicy, rs: RobotState, action, obs_class, duration, placed, failed,
                  obs5) -> RobotState:
    """Belief update from the step's (action, observation class) and the reactive timers and state.

    obs5: the step's recognised observables (detected, looking around, grasp attempt, warning, idle), (5,)
    bool, for the observation agent's state (``OBSERVATION_AGENT``)."""
    upd = belief_update(rp.model, rs.belief, action, obs_class)
    stored = placed | failed
    since = jnp.where(stored, 0.0, rs.since_place + duration)
    det, grasp, warn = obs5[0], obs5[2], obs5[3]
    helpless = rs.react != _NEEDS_HELP
    timeout = helpless & (since >= rp.reactive_time_limit) & ~stored
    after_attempt = helpless & rs.attempted & ~stored
    seen_grasp = grasp & det & ~warn
    # not detected and not acting: the original's observations 0 and 32/33 (ours cannot look around unseen)
    mapped = jnp.select([warn, seen_grasp, ~det & ~grasp], [_WARNED, _TASK_HUMAN, _NEEDS_HELP], rs.react)
    react = jnp.where(timeout | after_attempt, _NEEDS_HELP, mapped)
    attempted = jnp.where(after_attempt, False, jnp.where(timeout, rs.attempted, rs.attempted | seen_grasp))
    attempted = attempted & ~stored
    return RobotState(belief=upd.belief.astype(jnp.float32), since_place=since.astype(jnp.float32),
                      last_failed=jnp.asarray(failed), recovered=rs.recovered + upd.recovered.astype(jnp.int32),
                      react=jnp.asarray(react, jnp.int32), attempted=jnp.asarray(attempted))
