"""Environment parameters as data: the traced, vmappable ``EnvParams`` pytree of a rollout.

``Scenario`` (``fabric_jax.sim.rollout``) holds what fixes shapes and programs (sizes, backend,
step counts, task rules, the human config); ``EnvParams`` holds every number of the simulated
world that may change between runs without a recompile, as gymnax passes ``EnvParams`` into
``step``. ``rollout_pairs(..., env_params=p)`` takes one setting; ``fabric_jax.sim.study`` vmaps
the rollout over a batch of settings (leading axis on every leaf, ``stack_env_params``).

Fields (float32; SI units):

- ``gamma`` (): discount per decision step of the task utility U = sum_t gamma^t r_t.
- ``same_action_timeout`` (): s; a decision is triggered when the human's action has run this
  long (the event backend caps the step there; the MJX backend's tick loop ends there).
- ``decision_latency`` (): s the robot takes to decide (added to every step).
- ``p_miss`` (5,), ``p_false`` (5,): per sensed observable (``SENSED``: human detected, looking
  around, grasp attempt, warning, idle) the probability that a true observable is not reported
  / that a false one is reported. Flips are independent per observable, so observables that
  co-occur (detected + looking around + idle) stay co-occurring unless a flip breaks them.
- ``fatigue_slowdown`` (): a human action lasts ``1 + fatigue_slowdown * fatigue`` times longer
  at fatigue ``1 - effective stamina``.
- ``robot_effect_prob`` (5,): per robot action (idle, grasp, cancel, point, graspPlanning) the
  probability that it has its effect on a human in a task state (``humans.model`` rule 1: grasp
  -> RobotInterfered, point and graspPlanning -> Evaluating; idle and cancel have none).
- ``plan_answer`` (2,): the chance that a human of expertise 0 / 1 answers the robot's
  graspPlanning by going on itself (Evaluating; else it leaves the cube to the robot: TaskRobot).
- ``robot_grasp_success`` (): probability that a robot take-over picks the cube up (event
  backend: else the step passes without a placement; MJX: the effector's grasp closes).
- ``look_threshold`` (rad), ``warn_height`` (m), ``approach_speed`` (m/s), ``idle_speed`` (m/s):
  the MJX sensing thresholds (``fabric_jax.sim.sensing``).
- ``event``: ``EventParams`` (``fabric_jax.sim.event``): action durations (log-normal median and
  spread per human action, their speed dependence, hand speed at expertise 0 / 1), the robot's
  take-over duration, the human's placement accuracy at expertise 0 / 1 and its loss with
  fatigue (``acc_lo``, ``acc_hi``, ``fatigue_penalty``), the robot's placement accuracy
  (``robot_accuracy``) and the belt wait (``wait_time``, s before an untouched cube runs into the
  uninspected bin). The MJX backend takes placement accuracies, hand speeds and the belt wait
  from here too, so one setting means the same world under both backends.

``save_env_params`` / ``load_env_params`` write and read a setting as JSON (schema
``fabric_jax.sim.env_params/1``); ``env_params_to_dict`` / ``env_params_from_dict`` are the same
as plain dicts (e.g. from a Hydra config); missing keys take the defaults.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import struct
from fabric_jax.humans.model import DEFAULT_EFFECT_PROB
from fabric_jax.sim.event import EventParams, default_event_params
from fabric_jax.vocab import OBSERVABLES

__all__ = ["EnvParams", "EnvParamsError", "SENSED", "default_env_params", "as_env_params", "check_env_params",
           "stack_env_params", "env_params_to_dict", "env_params_from_dict", "save_env_params", "load_env_params",
           "fit_event_world", "SCHEMA"]

#: The sensed observables that ``p_miss`` / ``p_false`` index (the first five of the 9).
SENSED: tuple[str, ...] = OBSERVABLES[:5]
SCHEMA = "fabric_jax.sim.env_params/1"


class EnvParamsError(ValueError):
    """An EnvParams value (or file) is unusable; the message names the source and field."""


@struct.dataclass
class EnvParams:
    """The traced parameters of the simulated world (see the module docstring for each field)."""

    gamma: Any  # () float32
    same_action_timeout: Any  # () float32 s
    decision_latency: Any  # () float32 s
    p_miss: Any  # (5,) float32 per sensed observable
    p_false: Any  # (5,) float32 per sensed observable
    fatigue_slowdown: Any  # () float32
    robot_effect_prob: Any  # (5,) float32 per robot action
    plan_answer: Any  # (2,) float32 at expertise 0 / 1
    robot_grasp_success: Any  # () float32
    look_threshold: Any  # () float32 rad
    warn_height: Any  # () float32 m
    approach_speed: Any  # () float32 m/s
    idle_speed: Any  # () float32 m/s
    event: EventParams  # nested pytree (fabric_jax.sim.event)

    def replace(self, **kw) -> "EnvParams":
        """A copy with fields replaced; ``event_<name>=v`` replaces ``event.<name>``."""
        ev = {k[len("event_"):]: v for k, v in kw.items() if k.startswith("event_")}
        top = {k: v for k, v in kw.items() if not k.startswith("event_")}
        if ev:
            top["event"] = top.get("event", self.event).replace(**ev)
        return dataclasses.replace(self, **top)


_TOP = tuple(f.name for f in dataclasses.fields(EnvParams) if f.name != "event")
_EVENT = tuple(f.name for f in dataclasses.fields(EventParams))


def _f32(x):
    return jnp.asarray(np.asarray(x, np.float32))


def default_env_params(scenario=None, *, gamma=None, recognition_accuracy=None, same_action_timeout=None,
                       decision_latency=None, event: EventParams | None = None) -> EnvParams:
    """The default world of a ``Scenario`` (or of the keyword values, which win).

    gamma, recognition_accuracy, the task config's same_action_timeout and decision_latency
    come from the scenario; ``recognition_accuracy`` a sets p_miss = (0, (1-a)/2 x 4) and
    p_false = (0, (1-a)/8 x 4) (detection exact, gestures noisy); durations from the scene
    geometry (``default_event_params``) with the scene's belt wait.
    """
    sc = scenario
    g = gamma if gamma is not None else (sc.gamma if sc is not None else 0.98)
    a = recognition_accuracy if recognition_accuracy is not None else (
        sc.recognition_accuracy if sc is not None else 0.9)
    to = same_action_timeout if same_action_timeout is not None else (
        sc.task_config.same_action_timeout if sc is not None else 3.0)
    lat = decision_latency if decision_latency is not None else (
        sc.task_config.decision_latency if sc is not None else 0.2)
    if event is None:
        event = default_event_params(sc.scene if sc is not None else None, timeout=float(to))
    miss = np.array([0.0] + [(1.0 - a) / 2] * 4, np.float32)
    false = np.array([0.0] + [(1.0 - a) / 8] * 4, np.float32)
    p = EnvParams(gamma=_f32(g), same_action_timeout=_f32(to), decision_latency=_f32(lat), p_miss=_f32(miss),
                  p_false=_f32(false), fatigue_slowdown=_f32(0.5),
                  robot_effect_prob=_f32(np.asarray(DEFAULT_EFFECT_PROB)), plan_answer=_f32([0.0, 1.0]),
                  robot_grasp_success=_f32(0.99),
                  look_threshold=_f32(0.35), warn_height=_f32(0.35), approach_speed=_f32(0.05),
                  idle_speed=_f32(0.02), event=event)
    check_env_params(p)
    return p


def as_env_params(scenario, params=None) -> EnvParams:
    """``params`` as EnvParams: None -> the default world of the scenario's study setting
    (``fabric_jax.sim.study.setting_env_params``: hand-set departures from ``default_env_params``
    and the shipped calibration); an ``EventParams`` -> that world with this event model (the form
    older callers pass); an ``EnvParams`` as it is."""
    if params is None or isinstance(params, EventParams):
        from fabric_jax.sim.study import setting_env_params

        env = setting_env_params(getattr(scenario, "setting", "user_study"), scenario)
        return env if params is None else env.replace(event=params)
    if isinstance(params, EnvParams):
        return params
    raise EnvParamsError(f"EnvParams: expected EnvParams, EventParams or None, got {type(params).__name__}")


_PROB = ("p_miss", "p_false", "robot_grasp_success", "robot_effect_prob", "plan_answer")
_POS = ("gamma", "same_action_timeout", "look_threshold", "warn_height", "approach_speed", "idle_speed")
_NONNEG = ("decision_latency", "fatigue_slowdown")


def check_env_params(p: EnvParams, source: str = "EnvParams") -> None:
    """Host-side checks (concrete values only; traced values pass): finite, probabilities in
    [0, 1], gamma in (0, 1], times > 0. Raises ``EnvParamsError`` naming the field."""
    leaves = jax.tree_util.tree_leaves(p)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return

    def bad(field, msg):
        raise EnvParamsError(f"{source}: field '{field}': {msg}")

    for name in _TOP + tuple(f"event.{n}" for n in _EVENT):
        v = np.asarray(getattr(p.event, name[6:]) if name.startswith("event.") else getattr(p, name), np.float64)
        if not np.all(np.isfinite(v)):
            bad(name, "non-finite value")
        short = name.split(".")[-1]
        # acc_lo / acc_hi are the line's ends (a fit may extrapolate past [0, 1]; the accuracy is clipped)
        if short in _PROB or short == "robot_accuracy":
            if np.any((v < 0) | (v > 1)):
                bad(name, f"probability outside [0, 1]: {v.min():.6g}..{v.max():.6g}")
        elif short in _POS or short in ("wait_time", "ref_speed", "hand_speed_lo", "hand_speed_hi",
                                        "robot_grasp_median"):
            if np.any(v <= 0):
                bad(name, f"must be > 0, got {v.min():.6g}")
        elif short in _NONNEG or short in ("log_sigma", "robot_grasp_sigma"):
            if np.any(v < 0):
                bad(name, f"must be >= 0, got {v.min():.6g}")
    g = np.asarray(p.gamma)
    if np.any(g > 1):
        bad("gamma", f"must be in (0, 1], got {g.max():.6g}")
    for f in ("p_miss", "p_false"):
        if np.shape(getattr(p, f))[-1:] != (len(SENSED),):
            bad(f, f"shape {np.shape(getattr(p, f))}, expected (..., {len(SENSED)}) ({', '.join(SENSED)})")


def stack_env_params(params) -> EnvParams:
    """A list of EnvParams as one batch (leading axis on every leaf), for ``fabric_jax.sim.study``."""
    params = list(params)
    if not params:
        raise EnvParamsError("stack_env_params: no settings given")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *params)


def env_params_to_dict(p: EnvParams) -> dict:
    """Plain nested dict of lists/floats (``event`` a sub-dict)."""
    d = {f: np.asarray(getattr(p, f)).tolist() for f in _TOP}
    d["event"] = {f: np.asarray(getattr(p.event, f)).tolist() for f in _EVENT}
    return d


def env_params_from_dict(d: dict, base: EnvParams | None = None, source: str = "<dict>") -> EnvParams:
    """EnvParams from a (possibly partial) dict; absent keys keep ``base`` (default: the defaults).

    Unknown keys and wrong shapes raise ``EnvParamsError`` naming ``source`` and the field.
    """
    base = default_env_params() if base is None else base
    if not isinstance(d, dict):
        raise EnvParamsError(f"{source}: expected a mapping of EnvParams fields, got {type(d).__name__}")
    kw, ev = {}, {}
    for k, v in d.items():
        if k == "event":
            if not isinstance(v, dict):
                raise EnvParamsError(f"{source}: field 'event': expected a mapping")
            for ek, evv in v.items():
                if ek not in _EVENT:
                    raise EnvParamsError(f"{source}: field 'event.{ek}': unknown (known: {', '.join(_EVENT)})")
                ref = np.shape(getattr(base.event, ek))
                arr = np.asarray(evv, np.float32)
                if arr.shape != ref:
                    raise EnvParamsError(f"{source}: field 'event.{ek}': shape {arr.shape}, expected {ref}")
                ev[ek] = jnp.asarray(arr)
        elif k in _TOP:
            ref = np.shape(getattr(base, k))
            arr = np.asarray(v, np.float32)
            if arr.shape != ref:
                raise EnvParamsError(f"{source}: field '{k}': shape {arr.shape}, expected {ref}")
            kw[k] = jnp.asarray(arr)
        else:
            raise EnvParamsError(f"{source}: field '{k}': unknown (known: {', '.join(_TOP)}, event)")
    out = base.replace(**kw, **({"event": base.event.replace(**ev)} if ev else {}))
    check_env_params(out, source)
    return out


def save_env_params(p: EnvParams, path, meta: dict | None = None) -> Path:
    """Write one setting as JSON (atomic); ``meta``: free-form provenance (fit, date, ...)."""
    path = Path(path)
    blob = {"schema": SCHEMA, "meta": meta or {}, "params": env_params_to_dict(p)}
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(blob, indent=1))
    tmp.replace(path)
    return path


def load_env_params(path, base: EnvParams | None = None) -> EnvParams:
    """Read a setting written by ``save_env_params`` (absent fields keep ``base``)."""
    path = Path(path)
    try:
        blob = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise EnvParamsError(f"{path}: cannot read EnvParams: {e}") from e
    if not isinstance(blob, dict) or blob.get("schema") != SCHEMA:
        got = blob.get("schema") if isinstance(blob, dict) else None
        raise EnvParamsError(f"{path}: field 'schema': {got!r} (expected {SCHEMA})")
    return env_params_from_dict(blob.get("params", {}), base=base, source=str(path))


def fit_event_world(world: EnvParams, steps, tasks) -> tuple[EnvParams, int]:
    """``world`` with its event model (durations, belt wait, placement rates) fitted to a rollout.

    steps/tasks: the full-log ``StepLog`` / ``TaskLog`` (n_pairs, n_tasks[, max_steps]) of a rollout
    run in ``world`` (an MJX run, for the event backend to stand in for it); the fit is
    ``fabric_jax.sim.event.calibrate`` with the world's own fatigue slowdown and timeout.
    Returns (EnvParams, number of decision steps fitted on).
    """
    from fabric_jax.sim.event import calibrate, calibration_table

    tab = calibration_table(steps, tasks)
    ev = calibrate(tab, base=world.event, fatigue_slowdown=float(world.fatigue_slowdown),
                   timeout=float(world.same_action_timeout))
    return world.replace(event=ev), int(len(tab))
