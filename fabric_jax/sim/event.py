"""The event backend: action durations and outcome rates from distributions instead of physics.

Each decision step lasts until the next decision trigger. In the event backend the
human's action takes a log-normally distributed time whose median follows from the
scene's distances and the type's hand speed (or from a calibration fitted to MJX
runs, ``calibrate``); the step ends when the action is done or after the
same-action timeout, plus the decision latency. A placement lands in the right tray
with a probability that follows expertise and fatigue (human) or ``robot_accuracy``.

``true_observables`` is the event backend's sensing (what the human's action shows before recognition),
``sensed_grasp_failed`` the 6-bit code's grasp outcome (both with the original sampler's sensing rules,
``humans.model.Rules.sense_*``).
``EventParams`` is a pytree (vmappable); ``calibrate(step_table)`` fits its duration
and outcome parameters and the belt wait from a step table of MJX rollouts
(``calibration_table``), in the world the runs used (its hand-speed law), and ``save_calibration`` /
``load_calibration`` write and read them as JSON (the ``sim.calibration`` config key).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import struct
from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES

__all__ = ["EventParams", "default_event_params", "sample_duration", "human_accuracy", "calibrate",
           "calibration_table", "save_calibration", "load_calibration", "CalibrationError", "true_observables",
           "sensed_grasp_failed", "unstored_grasp"]

N_H = len(HUMAN_ACTIONS)


class CalibrationError(ValueError):
    """A calibration file or table is unusable; the message names the file and field."""


@struct.dataclass
class EventParams:
    """Duration and outcome model (SI units).

    log_median: (N_H,) log of the median duration of each human action at hand speed
    ``ref_speed``; log_sigma: (N_H,) log-normal spread; speed_exponent: () how much an action's
    duration scales with 1/speed (1 for reaching, 0 for gestures is per action: (N_H,));
    robot_grasp_median/sigma: robot take-over duration (s); hand_speed_lo/hi: hand speed of a
    type at expertise 0 / 1 (m/s); ref_speed: () m/s; acc_lo/acc_hi: the human's right-tray
    rate at expertise 0 / 1; fatigue_penalty: accuracy lost at full fatigue; robot_accuracy: ();
    wait_time: () s the cube waits in the pick zone before it runs off.
    """

    log_median: Any  # (N_H,) float32 log seconds
    log_sigma: Any  # (N_H,) float32
    speed_exponent: Any  # (N_H,) float32
    robot_grasp_median: Any  # () float32 s
    robot_grasp_sigma: Any  # () float32
    hand_speed_lo: Any  # () float32 m/s
    hand_speed_hi: Any  # () float32 m/s
    ref_speed: Any  # () float32 m/s
    acc_lo: Any  # () float32 probability
    acc_hi: Any  # () float32 probability
    fatigue_penalty: Any  # () float32 probability
    robot_accuracy: Any  # () float32 probability
    wait_time: Any  # () float32 s


def default_event_params(scene=None, timeout: float = 3.0) -> EventParams:
    """Durations derived from the scene geometry (``fabric_jax.sim.scene.SceneConfig``) and speeds.

    graspAttempt: hand from rest to the pick zone, to a tray and back, at the reference speed,
    plus a grasp; lookAround: head turn there and back; warnRobot: hand up to the warning pose;
    walkAway: the head's walk-away distance at walking speed; idle lasts until the timeout.
    """
    if scene is None:
        from fabric_jax.sim.scene import SceneConfig  # geometry only; no MJX import

        scene = SceneConfig()
    ref_speed = 0.5
    hand = np.asarray(scene.hand_rest)
    pick = np.array([scene.stop_x, 0.0, scene.cube_half])
    tray = np.array([scene.tray_x[len(scene.tray_x) // 2], scene.tray_y, scene.cube_half])
    reach = np.linalg.norm(pick - hand) + np.linalg.norm(tray - pick) + np.linalg.norm(hand - tray)
    warn = np.linalg.norm(np.asarray(scene.hand_warn) - hand)
    away = abs(scene.away_offset_y)
    ee = np.asarray(scene.ee_home)
    robot = np.linalg.norm(pick - ee) + np.linalg.norm(tray - pick) + np.linalg.norm(ee - tray)
    med = {
        "graspAttempt": reach / ref_speed + 0.3,
        "lookAround": 2 * scene.look_yaw / 1.5,  # head turns at 1.5 rad/s, there and back
        "idle": timeout,
        "walkAway": away / 1.2,  # walking speed 1.2 m/s
        "warnRobot": 2 * warn / ref_speed,
    }
    exp = {"graspAttempt": 1.0, "lookAround": 0.0, "idle": 0.0, "walkAway": 0.0, "warnRobot": 1.0}
    return EventParams(
        log_median=jnp.asarray([math.log(med[a]) for a in HUMAN_ACTIONS], jnp.float32),
        log_sigma=jnp.full((N_H,), 0.2, jnp.float32),
        speed_exponent=jnp.asarray([exp[a] for a in HUMAN_ACTIONS], jnp.float32),
        robot_grasp_median=jnp.float32(robot / 0.4 + 0.5),
        robot_grasp_sigma=jnp.float32(0.1),
        hand_speed_lo=jnp.float32(0.35), hand_speed_hi=jnp.float32(0.7), ref_speed=jnp.float32(ref_speed),
        acc_lo=jnp.float32(0.75), acc_hi=jnp.float32(0.98), fatigue_penalty=jnp.float32(0.15),
        robot_accuracy=jnp.float32(0.97), wait_time=jnp.float32(scene.wait_time),
    )


def hand_speed(params: EventParams, expertise):
    return params.hand_speed_lo + (params.hand_speed_hi - params.hand_speed_lo) * expertise


def sample_duration(key, params: EventParams, human_action, expertise):
    """Duration (s) of one human action for a type of the given (effective) expertise."""
    speed = hand_speed(params, expertise)
    log_med = params.log_median[human_action] + params.speed_exponent[human_action] * jnp.log(params.ref_speed / speed)
    return jnp.exp(log_med + params.log_sigma[human_action] * jax.random.normal(key))


def sample_robot_duration(key, params: EventParams):
    return params.robot_grasp_median * jnp.exp(params.robot_grasp_sigma * jax.random.normal(key))


def human_accuracy(params: EventParams, expertise, fatigue):
    """Probability that a human placement lands in the right tray."""
    acc = params.acc_lo + (params.acc_hi - params.acc_lo) * expertise - params.fatigue_penalty * fatigue
    return jnp.clip(acc, 0.0, 1.0)


def true_observables(h, s, away, sampler: bool, rules=None, prev_h=None, ends_unstored=None):
    """The event backend's sensing before recognition: ((5,) bool detected / looking around / grasp attempt /
    warning / idle, away after the step (bool)).

    h: the human action carried out (``HUMAN_ACTIONS`` index); s: the human's state after the step; away: the
    human walked away earlier in the subtask and has not come back (bool); sampler: the original simulator's
    humans (``Rules.mc_sampler``, static).

    A gesture at the station is detected; looking around is not acting on the task, so it reads as idle too
    (detected + looking around + idle); a grasp attempt and a warning are detected and not idle. With the
    sampler, as the original's simulated human and observation agent recorded its observables: a walkAway takes
    the human out of range with its head turned away (looking around alone), and it stays out of range while
    it idles (no observable at all) until a grasp attempt, a look around or a warning brings it back; the
    look around that brings it back faces the station (detected + idle, not looking around). Without the
    sampler a human in Recovery, or walking away, is not detected and nothing else is reported.

    rules (``humans.model.Rules``, static; None: none of its sensing rules), with the sampler: ``
    sense_warn_keeps_bits`` (R2) a detected warning right after a look around (prev_h, the previous step's action
    in the package, -1 at its start) keeps looking around, right after a grasp keeps the grasp attempt (its
    outcome: ``sensed_grasp_failed``); ``sense_withdrawn_grasp_idle`` (R3) a detected grasp in the step the
    package ends without the human storing it (ends_unstored, bool) reads detected + idle.
    """
    ga, look, idle, walk, warn = (HUMAN_ACTIONS.index(a) for a in ("graspAttempt", "lookAround", "idle",
                                                                   "walkAway", "warnRobot"))
    if sampler:
        away_next = (h == walk) | (away & (h == idle))
        detected = ~away_next
        looking = (h == walk) | ((h == look) & ~away)
    else:
        away_next = jnp.zeros_like(away)
        detected = (h != walk) & (s != HUMAN_STATES.index("Recovery"))
        looking = h == look
    grasp, warning, idling = detected & (h == ga), detected & (h == warn), detected & ((h == idle) | (h == look))
    if sampler and rules is not None and rules.sense_warn_keeps_bits:
        keep = warning & (jnp.asarray(prev_h) >= 0)
        looking = looking | (keep & (prev_h == look))
        grasp = grasp | (keep & (prev_h == ga))
    if sampler and rules is not None and rules.sense_withdrawn_grasp_idle:
        withdrawn = detected & (h == ga) & jnp.asarray(ends_unstored, bool)
        looking, grasp, warning = looking & ~withdrawn, grasp & ~withdrawn, warning & ~withdrawn
        idling = idling | withdrawn
    return jnp.stack([detected, looking, grasp, warning, idling]), away_next


def unstored_grasp(h, s):
    """bool: a grasp attempt (h) after which the human has not stored the package (s, its state after the step,
    is not GlobalSuccess): R1's failed grasp (``Rules.sense_unstored_grasp_fails``; the MJX backend uses it too)."""
    return (h == HUMAN_ACTIONS.index("graspAttempt")) & (s != HUMAN_STATES.index("GlobalSuccess"))


def sensed_grasp_failed(h, s, rules=None, prev_h=None, prev_failed=None):
    """bool: the 6-bit code's "grasp failed" flag of a step (rules: ``humans.model.Rules`` with the original's
    sampler, static; None without it: none of its sensing rules).

    h: the human action carried out; s: the human's state after the step. The grasp failed when the human's MDP
    moved to FailedToGrasp; with ``rules.sense_unstored_grasp_fails`` (R1) whenever it did not store the package
    (s is not GlobalSuccess), as the original's HumanAgent reported it. With ``rules.sense_warn_keeps_bits``
    (R2) a warning right after a grasp (prev_h) keeps that grasp's flag (prev_failed, bool).
    """
    ga, warn = HUMAN_ACTIONS.index("graspAttempt"), HUMAN_ACTIONS.index("warnRobot")
    if rules is not None and rules.sense_unstored_grasp_fails:
        failed = unstored_grasp(h, s)
    else:
        failed = (h == ga) & (s == HUMAN_STATES.index("FailedToGrasp"))
    if rules is not None and rules.sense_warn_keeps_bits:
        failed = failed | ((h == warn) & (prev_h == ga) & jnp.asarray(prev_failed, bool))
    return failed


# --------------------------------------------------------------------------- calibration


def calibration_table(steps, tasks):
    """The valid steps of a rollout as the table ``calibrate`` reads (one row per decision step).

    steps/tasks: ``StepLog`` (n_pairs, n_tasks, max_steps) and ``TaskLog`` (n_pairs, n_tasks) of a
    full-log rollout (either backend). Columns: pair, task, step, human_action, action_duration
    (0 where cut), duration (s, the step's), expertise, fatigue, human_placed, human_correct,
    robot_placed, robot_correct, outcome (0 the subtask goes on, 1 success, 2 a wrong placement,
    3 run-off: the subtask failed with no placement, the cube left on the belt), gave_up (the human
    is in GlobalFail after the step), subtask_time (s from the subtask's start to the step's end).
    """
    import pandas as pd

    if steps.placed_by is None or steps.human_action is None or steps.duration is None:
        raise CalibrationError("calibration_table: the step log lacks actions/placements (log_steps=False?)")
    valid = np.asarray(steps.valid)
    if valid.ndim != 3:
        raise CalibrationError(f"calibration_table: StepLog.valid has shape {valid.shape}, expected 3 axes")
    sel = valid.ravel()
    p, t, k = np.meshgrid(*(np.arange(n) for n in valid.shape), indexing="ij")
    by_all = np.asarray(steps.placed_by)
    obs = np.asarray(steps.obs)
    succ, fail = obs[..., 7] & valid, obs[..., 8] & valid
    outcome = np.where(succ, 1, np.where(fail & (by_all > 0), 2, np.where(fail, 3, 0)))
    # time since the subtask began: step durations summed, restarted after each ended subtask
    dur = np.where(valid, np.asarray(steps.duration, np.float64), 0.0)
    cum = np.cumsum(dur, axis=-1)
    ended = (succ | fail).astype(np.float64)
    start = np.maximum.accumulate(np.concatenate([np.zeros_like(cum[..., :1]), (cum * ended)[..., :-1]], -1), -1)
    gave_up = (np.asarray(steps.human_state) == HUMAN_STATES.index("GlobalFail")
               if steps.human_state is not None else np.zeros(valid.shape, bool))
    by = by_all.ravel()[sel]
    ok = np.asarray(steps.placed_ok).ravel()[sel]
    per_task = lambda a: np.broadcast_to(np.asarray(a)[..., None], valid.shape).ravel()[sel]
    return pd.DataFrame({
        "pair": p.ravel()[sel], "task": t.ravel()[sel], "step": k.ravel()[sel],
        "human_action": np.asarray(steps.human_action).ravel()[sel],
        "action_duration": np.asarray(steps.action_duration, np.float64).ravel()[sel],
        "duration": dur.ravel()[sel],
        "expertise": per_task(tasks.expertise), "fatigue": per_task(tasks.fatigue),
        "human_placed": by == 1, "human_correct": (by == 1) & ok,
        "robot_placed": by == 2, "robot_correct": (by == 2) & ok,
        "outcome": outcome.ravel()[sel], "gave_up": gave_up.ravel()[sel],
        "subtask_time": (cum - start).ravel()[sel],
    })


def calibrate(steps, base: EventParams | None = None, fatigue_slowdown: float | None = None,
              timeout: float | None = None) -> EventParams:
    """Fit durations and outcome rates from a step table of (MJX) rollouts.

    Needs the columns ``human_action`` (index), ``action_duration`` (s, the completed action's
    duration, NaN or 0 where it was cut by a trigger), ``expertise``, and for outcome rates
    ``human_placed``, ``human_correct``, ``robot_placed``, ``robot_correct``, ``fatigue``.
    Log-durations are regressed on log(ref_speed / hand speed) per action (median and robust
    spread: 1.4826 x the median absolute deviation);
    accuracies by least squares on expertise and fatigue. Missing actions keep ``base``'s values.
    fatigue_slowdown: the ``EnvParams.fatigue_slowdown`` the runs used (hand speed divided by
    ``1 + fatigue_slowdown * fatigue``); with a ``fatigue`` column it is taken out of the durations.
    base (default: the default world's, ``as_env_params(None).event``; fatigue_slowdown likewise):
    the event parameters of the world the runs used (``as_env_params(scenario).event`` for
    MJX runs of a scenario): its hand-speed law (``hand_speed_lo/hi``, ``ref_speed``,
    ``speed_exponent``) is what the MJX hand moved at, so it is taken out of the durations and kept
    in the result; fitting with another law (e.g. the defaults' 0.35-0.7 m/s against a calibrated
    world's 0.52-0.50 m/s) mis-scales the durations per expertise.
    timeout (s, default: the world's ``same_action_timeout``): durations are recorded only for
    actions that end before it (in both backends), so the log-normal is fitted as truncated there:
    its median and spread are those whose truncated samples, over the table's rows, have the
    table's median and median absolute deviation of log-duration (a fit of the recorded durations
    as if untruncated makes the event backend, which truncates its samples again, too short).
    With the columns ``outcome``, ``gave_up``, ``subtask_time``, ``duration`` (``calibration_table``)
    the belt wait ``wait_time`` is fitted from the run-offs (median time to run-off less half a
    median step, the event backend's mean delay in noticing it).
    """
    import pandas as pd

    if base is None or fatigue_slowdown is None or timeout is None:
        from fabric_jax.sim.params import as_env_params  # params imports this module

        world = as_env_params(None)
        base = world.event if base is None else base
        fatigue_slowdown = float(world.fatigue_slowdown) if fatigue_slowdown is None else fatigue_slowdown
        timeout = float(world.same_action_timeout) if timeout is None else timeout
    df = pd.DataFrame(steps)
    need = {"human_action", "action_duration", "expertise"}
    missing = need - set(df.columns)
    if missing:
        raise CalibrationError(f"calibrate: step table lacks column(s) {sorted(missing)}")
    log_med = np.asarray(base.log_median, np.float64).copy()
    log_sig = np.asarray(base.log_sigma, np.float64).copy()
    exps = np.asarray(base.speed_exponent, np.float64)
    ref = float(base.ref_speed)
    d = df[np.isfinite(df["action_duration"]) & (df["action_duration"] > 0)]
    for a in range(N_H):
        g = d[d["human_action"] == a]
        if len(g) < 5:
            continue
        speed = float(base.hand_speed_lo) + (float(base.hand_speed_hi) - float(base.hand_speed_lo)) * g["expertise"].to_numpy()
        shift = exps[a] * np.log(ref / speed)
        if "fatigue" in g.columns:
            shift = shift + exps[a] * np.log1p(fatigue_slowdown * g["fatigue"].to_numpy(np.float64))
        log_d = np.log(g["action_duration"].to_numpy(np.float64))
        y = log_d - shift
        log_med[a] = float(np.median(y))
        # robust spread (1.4826 x median absolute deviation = sigma for a log-normal): physics
        # durations are multi-modal (an action already at its pose ends within a tick), and a
        # std inflated by those would censor the event backend's samples at the timeout far
        # more often than the MJX runs were
        log_sig[a] = float(max(1.4826 * np.median(np.abs(y - log_med[a])), 1e-3))
        log_med[a], log_sig[a] = _truncated_fit(log_d, shift, math.log(timeout), log_med[a], log_sig[a])
    kw = dict(log_median=jnp.asarray(log_med, jnp.float32), log_sigma=jnp.asarray(log_sig, jnp.float32))
    if {"human_placed", "human_correct", "fatigue"} <= set(df.columns):
        h = df[df["human_placed"].astype(bool)]
        if len(h) >= 10:
            X = np.stack([np.ones(len(h)), h["expertise"].to_numpy(), h["fatigue"].to_numpy()], 1)
            coef, *_ = np.linalg.lstsq(X, h["human_correct"].astype(float).to_numpy(), rcond=None)
            kw.update(acc_lo=jnp.float32(coef[0]), acc_hi=jnp.float32(coef[0] + coef[1]),
                      fatigue_penalty=jnp.float32(-coef[2]))
    if {"robot_placed", "robot_correct"} <= set(df.columns):
        r = df[df["robot_placed"].astype(bool)]
        if len(r) >= 10:
            kw.update(robot_accuracy=jnp.float32(r["robot_correct"].astype(float).mean()))
    if {"outcome", "gave_up", "subtask_time", "duration"} <= set(df.columns):
        # belt wait: cubes nobody placed and nobody gave up on ran off subtask_time s after their
        # subtask began (in MJX: the belt's transport, the wait, the run into the bin, the latency).
        # The event backend notices a run-off at the end of the first step past wait_time, half a
        # step later on average: take that half step off.
        off = df[(df["outcome"] == 3) & ~df["gave_up"].astype(bool)]
        if len(off) >= 5:
            wait = float(np.median(off["subtask_time"])) - 0.5 * float(np.median(df["duration"]))
            kw.update(wait_time=jnp.float32(max(wait, 1e-3)))
    return base.replace(**kw)


def _truncated_fit(log_d, shift, log_cut, mu0, sigma0):
    """(mu, sigma) of a log-normal whose samples exp(mu + shift_i + sigma z), kept below exp(log_cut),
    have over the rows i the median and median absolute deviation of ``log_d`` (log s). Starts from
    the untruncated (mu0, sigma0) and keeps it where no such pair exists (e.g. a zero spread)."""
    from scipy import optimize, special

    m = float(np.median(log_d))
    s = float(np.median(np.abs(log_d - m)))
    if s <= 0.0 or not np.all(log_d < log_cut):
        return mu0, sigma0
    ncdf = special.ndtr

    def cdf(x, mu, sig):  # the truncated samples' CDF at log-duration x, mixed over the rows
        return np.mean(np.minimum(ncdf((x - shift - mu) / sig) / np.maximum(ncdf((log_cut - shift - mu) / sig), 1e-300), 1.0))

    def resid(p):
        mu, sig = p[0], math.exp(p[1])
        return [cdf(m, mu, sig) - 0.5, cdf(m + s, mu, sig) - cdf(m - s, mu, sig) - 0.5]

    fit = optimize.least_squares(resid, [mu0, math.log(min(max(sigma0, 2e-3), 10.0))], bounds=([-np.inf, math.log(1e-3)], [np.inf, math.log(20.0)]))
    if not fit.success or np.max(np.abs(fit.fun)) > 1e-3:
        return mu0, sigma0
    return float(fit.x[0]), float(math.exp(fit.x[1]))


def save_calibration(params: EventParams, path) -> Path:
    path = Path(path)
    blob = {f.name: np.asarray(getattr(params, f.name)).tolist() for f in dataclasses.fields(EventParams)}
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps({"schema": "fabric_jax.sim.event_calibration/1", "params": blob}, indent=2))
    tmp.replace(path)
    return path


def load_calibration(path) -> EventParams:
    path = Path(path)
    try:
        blob = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CalibrationError(f"{path}: cannot read calibration: {e}") from e
    if blob.get("schema") != "fabric_jax.sim.event_calibration/1":
        raise CalibrationError(f"{path}: field 'schema': {blob.get('schema')!r} (expected fabric_jax.sim.event_calibration/1)")
    p = blob.get("params", {})
    base = default_event_params()
    kw = {}
    for f in dataclasses.fields(EventParams):
        if f.name not in p:
            raise CalibrationError(f"{path}: field 'params.{f.name}' missing")
        ref = np.asarray(getattr(base, f.name))
        arr = np.asarray(p[f.name], np.float32)
        if arr.shape != ref.shape or not np.all(np.isfinite(arr)):
            raise CalibrationError(f"{path}: field 'params.{f.name}': expected finite values of shape {ref.shape}")
        kw[f.name] = jnp.asarray(arr)
    return EventParams(**kw)
