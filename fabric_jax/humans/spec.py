"""Names and indices of the simulated human's MDP, the robot's actions and the traits.

The human MDP (see DESIGN.md and ``shared/reference/diagrams/human_model_v2.png``)
has 12 states and 5 actions, in the order of the reference POMDPX files. The robot
actions are those of the A-POMDP, in its file order. A human *type* is a point
``(expertise, stamina, attention, collaborativeness)`` in ``[0, 1]^4``; 1 is the
"good" end of each trait (expert, non-tired, attentive, collaborative).
"""

from __future__ import annotations

__all__ = [
    "HUMAN_STATES", "HUMAN_ACTIONS", "ROBOT_ACTIONS", "TRAITS", "TRAIT_EXTREMES",
    "APOMDP_STATES", "GROUND_TRUTH", "S", "A", "R_A", "state", "action", "robot_action",
]

HUMAN_STATES: tuple[str, ...] = (
    "TaskHuman", "GlobalSuccess", "GlobalFail", "FailedToGrasp", "NoAttention", "Evaluating",
    "Tired", "Recovery", "RobotInterfered", "WarningTheRobot", "RobotIsWarned", "TaskRobot",
)
HUMAN_ACTIONS: tuple[str, ...] = ("graspAttempt", "lookAround", "idle", "walkAway", "warnRobot")
ROBOT_ACTIONS: tuple[str, ...] = ("idle", "grasp", "cancel", "point", "graspPlanning")

S = len(HUMAN_STATES)
A = len(HUMAN_ACTIONS)
R_A = len(ROBOT_ACTIONS)

TRAITS: tuple[str, ...] = ("expertise", "stamina", "attention", "collaborativeness")
# (trait value 0 extreme, trait value 1 extreme): names of the tables in data/trait_tables.json,
# i.e. of the reference files human_models/traits/<name>.POMDPx. There is no "attentive" file:
# the attentive extreme is the average human.
TRAIT_EXTREMES: dict[str, tuple[str, str]] = {
    "expertise": ("beginner", "expert"),
    "stamina": ("tired", "non_tired"),
    "attention": ("distracted", "average"),
    "collaborativeness": ("non_collaborative", "collaborative"),
}
# Words used in the names of the 16 known types, (low, high) per trait.
TRAIT_WORDS: dict[str, tuple[str, str]] = {
    "expertise": ("beginner", "expert"),
    "stamina": ("stamina-low", "stamina-high"),
    "attention": ("distracted", "attentive"),
    "collaborativeness": ("noncollaborative", "collaborative"),
}

# The user-study A-POMDP's states (fabric_jax.models.library is the authority; this is the
# DESIGN.md order, used for the ground-truth map when no model is given).
APOMDP_STATES: tuple[str, ...] = (
    "TaskHuman", "MayNotBeCapable", "MayBeTired", "NoFocus", "NeedsToBeReminded", "NeedsHelp",
    "NotWantHelp", "WarningReceived", "GlobalSuccess", "GlobalFail", "TaskRobot", "HumanDoingOk",
)

# Human true state -> the A-POMDP state the robot should believe. FailedToGrasp maps to
# MayNotBeCapable only after `repeat_fail` consecutive failed grasps (see model.ground_truth);
# a single failure is still "TaskHuman".
GROUND_TRUTH: dict[str, str] = {
    "TaskHuman": "TaskHuman",
    "GlobalSuccess": "GlobalSuccess",
    "GlobalFail": "GlobalFail",
    "FailedToGrasp": "MayNotBeCapable",
    "NoAttention": "NoFocus",
    "Evaluating": "TaskHuman",
    "Tired": "MayBeTired",
    "Recovery": "NeedsHelp",
    "RobotInterfered": "TaskRobot",
    "WarningTheRobot": "WarningReceived",
    "RobotIsWarned": "WarningReceived",
    "TaskRobot": "TaskRobot",
}


def _idx(names, name, kind):
    try:
        return names.index(name)
    except ValueError:
        raise KeyError(f"unknown {kind} {name!r}; known: {', '.join(names)}") from None


def state(name: str) -> int:
    """Index of a human state."""
    return _idx(HUMAN_STATES, name, "human state")


def action(name: str) -> int:
    """Index of a human action."""
    return _idx(HUMAN_ACTIONS, name, "human action")


def robot_action(name: str) -> int:
    """Index of a robot action."""
    return _idx(ROBOT_ACTIONS, name, "robot action")
