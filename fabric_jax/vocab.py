"""The project's fixed vocabulary: observables, actions and states, as name tuples and IntEnums.

JAX-free (stdlib only), so the runtime and the tools can import it without JAX. Every
other module takes these names and indices from here; the orders are those of the
reference files and the design (changing one changes every artefact's meaning).

- ``OBSERVABLES`` / ``Observable``: the 9 boolean observables; bit ``i`` of the 9-bit
  code is ``OBSERVABLES[i]`` (see ``fabric_jax.models.observations``).
- ``ABPS_BITS`` / ``AbpsBit``: the 6 bits of the ABPS per-step code.
- ``GESTURES`` / ``Gesture``: the labels of gesture recognition (``none`` = no gesture).
- ``ROBOT_ACTIONS`` / ``RobotAction``: the A-POMDP's actions, in its file order.
- ``HUMAN_ACTIONS`` / ``HumanAction``: the simulated human MDP's actions.
- ``HUMAN_STATES`` / ``HumanMdpState``: the simulated human MDP's 12 states (not
  ``fabric_jax.humans.model.HumanState``, the human's dynamic state).
- ``APOMDP_STATES`` / ``ApomdpState``: the user-study A-POMDP's 12 states (DESIGN.md order;
  a loaded model's own ``states`` are authoritative for that model).
- ``REACTIVE_ACTIONS``: the actions of a reactive (MDP) library entry.
"""

from __future__ import annotations

import enum

__all__ = [
    "OBSERVABLES", "N_OBSERVABLES", "Observable",
    "ABPS_BITS", "N_ABPS_BITS", "AbpsBit",
    "GESTURES", "Gesture",
    "ROBOT_ACTIONS", "RobotAction", "REACTIVE_ACTIONS",
    "HUMAN_ACTIONS", "HumanAction",
    "HUMAN_STATES", "HumanMdpState",
    "APOMDP_STATES", "ApomdpState",
]


def _enum(name: str, names: tuple[str, ...]) -> type[enum.IntEnum]:
    """An IntEnum whose member ``names[i]`` has value ``i`` (member names as written)."""
    return enum.IntEnum(name, [(n, i) for i, n in enumerate(names)], module=__name__)


#: The 9 raw observables; bit i of the 9-bit code.
OBSERVABLES: tuple[str, ...] = (
    "human_detected", "looking_around", "grasp_attempt", "warning", "idle",
    "task_success", "task_fail", "subtask_success", "subtask_fail",
)
N_OBSERVABLES = len(OBSERVABLES)
Observable = _enum("Observable", OBSERVABLES)

#: The ABPS 6-bit code's bits, in order.
ABPS_BITS: tuple[str, ...] = (
    "human_detected", "looking_around", "grasped_successfully", "grasp_failed", "warning", "idle",
)
N_ABPS_BITS = len(ABPS_BITS)
AbpsBit = _enum("AbpsBit", ABPS_BITS)

#: Gesture recognition labels (row/column order of the sensing confusion matrix).
GESTURES: tuple[str, ...] = ("none", "lookAround", "graspAttempt", "warning", "idle")
Gesture = _enum("Gesture", GESTURES)

#: The A-POMDP's robot actions, in its file order.
ROBOT_ACTIONS: tuple[str, ...] = ("idle", "grasp", "cancel", "point", "graspPlanning")
RobotAction = _enum("RobotAction", ROBOT_ACTIONS)
#: The actions of a reactive (MDP) library entry.
REACTIVE_ACTIONS: tuple[str, ...] = ("idle", "grasp", "cancel")

#: The human MDP's actions, in the reference POMDPX order.
HUMAN_ACTIONS: tuple[str, ...] = ("graspAttempt", "lookAround", "idle", "walkAway", "warnRobot")
HumanAction = _enum("HumanAction", HUMAN_ACTIONS)

#: The human MDP's states, in the reference POMDPX order.
HUMAN_STATES: tuple[str, ...] = (
    "TaskHuman", "GlobalSuccess", "GlobalFail", "FailedToGrasp", "NoAttention", "Evaluating",
    "Tired", "Recovery", "RobotInterfered", "WarningTheRobot", "RobotIsWarned", "TaskRobot",
)
HumanMdpState = _enum("HumanMdpState", HUMAN_STATES)

#: The user-study A-POMDP's states (DESIGN.md order).
APOMDP_STATES: tuple[str, ...] = (
    "TaskHuman", "MayNotBeCapable", "MayBeTired", "NoFocus", "NeedsToBeReminded", "NeedsHelp",
    "NotWantHelp", "WarningReceived", "GlobalSuccess", "GlobalFail", "TaskRobot", "HumanDoingOk",
)
ApomdpState = _enum("ApomdpState", APOMDP_STATES)
