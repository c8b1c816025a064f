"""Sensing: the 9 boolean observables from the physical state, then a
gesture-recognition confusion model.

Order (``OBSERVABLES``, shared with ``fabric_jax.models.observations``):
human detected, looking around, grasp attempt, warning, idle, task success,
task fail, subtask success, subtask fail.

From the state (``true_observables``):

- human detected: the hand is inside the workspace (x, y box of the scene).
- looking around: detected and ``|head yaw| > look_threshold``.
- warning: detected and the hand raised above ``warn_height`` (the stop gesture).
- grasp attempt: detected, not warning, and the hand moves toward the cube
  (speed component toward it > ``approach_speed``) or holds it.
- idle: detected, hand speed < ``idle_speed``, not warning and not grasping (looking around
  with resting hands is idle too: the original's sensing reports detected + looking around +
  idle for a look-around).
- task success / fail: the task counters reached a terminal condition.
- subtask success / fail: the tray sensors (and the bin) reported during the
  last tick.

Recognition (``observe``): the gesture-like observables (looking around, grasp
attempt, warning, idle) come from one recognised gesture label. The true label
(none / lookAround / graspAttempt / warning / idle, by priority warning >
grasp > looking > idle) is passed through a confusion matrix
``C[true, recognised]`` (default: ``accuracy`` on the diagonal, the rest
spread evenly); detection, task and tray sensing are exact. The rollouts' MJX backend instead
flips each observable independently (``fabric_jax.sim.rollout.sense_flip`` with the
``EnvParams`` miss / false-report rates), so co-occurring observables survive recognition.
The thresholds are pytree leaves (traced: ``EnvParams`` sets them per rollout).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import struct
from fabric_jax.sim.physics import HOLDER_HUMAN, PhysState
from fabric_jax.sim.scene import SceneParams

__all__ = [
    "OBSERVABLES",
    "GESTURES",
    "SensingParams",
    "SensingConfigError",
    "sensing_params",
    "true_observables",
    "gesture_label",
    "observe",
    "recognise",
]

OBSERVABLES = (
    "human_detected", "looking_around", "grasp_attempt", "warning", "idle",
    "task_success", "task_fail", "subtask_success", "subtask_fail",
)
GESTURES = ("none", "lookAround", "graspAttempt", "warning", "idle")
# observable index of each gesture label (none -> no bit)
_GESTURE_BIT = (-1, 1, 2, 3, 4)


class SensingConfigError(ValueError):
    """Sensing parameters are invalid; the message names the field."""


@struct.dataclass
class SensingParams:
    """Thresholds (m, m/s, rad; scalar leaves, may be traced) and the confusion matrix ((5, 5))."""

    confusion: jax.Array  # (5, 5) float32
    look_threshold: float = 0.35  # () rad
    warn_height: float = 0.35  # () m
    approach_speed: float = 0.05  # () m/s
    idle_speed: float = 0.02  # () m/s


def sensing_params(accuracy: float = 0.9, confusion=None, **thresholds) -> SensingParams:
    """Build and validate ``SensingParams``.

    ``accuracy`` in [0, 1]: probability a gesture is recognised correctly
    (errors uniform over the other 4 labels). ``confusion``: an explicit
    row-stochastic (5, 5) matrix instead (rows: true label in ``GESTURES``).
    """
    if confusion is None:
        if not (isinstance(accuracy, (int, float)) and math.isfinite(accuracy) and 0 <= accuracy <= 1):
            raise SensingConfigError(f"SensingParams: field 'accuracy': must be in [0, 1], got {accuracy!r}")
        n = len(GESTURES)
        c = np.full((n, n), (1.0 - accuracy) / (n - 1))
        np.fill_diagonal(c, accuracy)
    else:
        c = np.asarray(confusion, np.float64)
        if c.shape != (len(GESTURES), len(GESTURES)):
            raise SensingConfigError(f"SensingParams: field 'confusion': shape {c.shape}, expected (5, 5)")
        if not np.all(np.isfinite(c)) or np.any(c < 0):
            raise SensingConfigError("SensingParams: field 'confusion': entries must be finite and >= 0")
        bad = np.flatnonzero(np.abs(c.sum(1) - 1) > 1e-6)
        if bad.size:
            raise SensingConfigError(
                f"SensingParams: field 'confusion': row {GESTURES[bad[0]]!r} sums to {c[bad[0]].sum():.6g}, not 1")
    for k, v in thresholds.items():
        if k not in ("look_threshold", "warn_height", "approach_speed", "idle_speed"):
            raise SensingConfigError(f"SensingParams: unknown field {k!r}")
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise SensingConfigError(f"SensingParams: field '{k}': must be a finite value > 0, got {v!r}")
    return SensingParams(confusion=jnp.asarray(c, jnp.float32), **{k: float(v) for k, v in thresholds.items()})


def true_observables(params: SceneParams, state: PhysState, sensing: SensingParams | None = None) -> jax.Array:
    """bool ``(9,)``: the observables as the physical state defines them (no noise)."""
    sp = sensing_params() if sensing is None else sensing
    cfg = params.cfg
    hand = state.mocap_pos[0]
    cube = state.data.qpos
    detected = ((hand[0] >= cfg.workspace_x[0]) & (hand[0] <= cfg.workspace_x[1])
                & (hand[1] >= cfg.workspace_y[0]) & (hand[1] <= cfg.workspace_y[1]))
    looking = detected & (jnp.abs(state.head_yaw) > sp.look_threshold)
    warning = detected & (hand[2] > sp.warn_height)
    to_cube = cube - hand
    dist = jnp.sqrt(jnp.sum(to_cube ** 2))
    approach = jnp.sum(state.hand_vel * to_cube) / jnp.maximum(dist, 1e-6)
    holding = state.holder == HOLDER_HUMAN
    grasp = detected & ~warning & ((approach > sp.approach_speed) | holding)
    speed = jnp.sqrt(jnp.sum(state.hand_vel ** 2))
    idle = detected & (speed < sp.idle_speed) & ~warning & ~grasp
    task_success = state.done & state.task_success
    task_fail = state.done & ~state.task_success
    ev = state.events
    return jnp.stack([detected, looking, grasp, warning, idle, task_success, task_fail,
                      ev.subtask_success, ev.subtask_fail])


def gesture_label(obs_true: jax.Array) -> jax.Array:
    """int32 label in ``GESTURES`` from a true observable vector (priority order)."""
    det, look, grasp, warn, idle = (obs_true[..., i] for i in range(5))
    lab = jnp.where(idle, 4, 0)
    lab = jnp.where(look, 1, lab)
    lab = jnp.where(grasp, 2, lab)
    lab = jnp.where(warn, 3, lab)
    return jnp.where(det, lab, 0).astype(jnp.int32)


def observe(key: jax.Array, params: SceneParams, state: PhysState,
            sensing: SensingParams | None = None) -> jax.Array:
    """bool ``(9,)``: sensed observables (gestures through the confusion model).

    When the human is not detected no gesture is reported.
    """
    sp = sensing_params() if sensing is None else sensing
    true = true_observables(params, state, sp)
    gest = recognise(key, gesture_label(true), true[0], sp)
    return jnp.concatenate([true[:1], gest, true[5:]])


def recognise(key: jax.Array, label, detected, sensing: SensingParams) -> jax.Array:
    """bool ``(4,)``: the looking / grasp / warning / idle bits of the recognised gesture.

    ``label``: true gesture (``GESTURES`` index), passed through ``sensing.confusion``; nothing
    is reported when ``detected`` is false.
    """
    rec = jax.random.categorical(key, jnp.log(jnp.maximum(sensing.confusion[label], 1e-30)))
    rec = jnp.where(detected, rec, 0)
    bits = jnp.asarray(_GESTURE_BIT)[rec]
    return jnp.arange(1, 5) == bits
