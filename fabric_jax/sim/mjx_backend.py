"""The MJX backend: the conveyor scene's physics decides how long a decision step lasts and what
happens in it (``Scenario(backend="mjx")``; used through ``rollout`` / ``rollout_pairs`` /
``run_task``, which share their decision-step scan with the event backend).

One decision step (``MjxBackend.resolve``), after the robot chose ``r`` and the human MDP chose
``h`` (and moved to its next state ``s'``):

1. Commands. The human's MDP action becomes the hand/head controller's target
   (``physics.env_step``); a human in Recovery stays away (walkAway), a human in GlobalFail
   gives up (idles, and the belt runs the cube off into the bin); a human or robot holding the
   cube finishes the placement first (a robot only drops it on cancel). The MDP decides whether
   the human's grasp succeeds (``s'`` = GlobalSuccess: the grasp closes once the hand reaches
   the cube in the pick zone; else it fails on contact); the physics decides whether and when
   the hand gets there, which tray the cube is carried to (``human_p_correct``, from expertise
   and fatigue; the robot's ``robot_p_correct`` = 0.97), where it lands, and whether the cube
   runs off the belt first. An action the actor is still running is continued, not restarted.
2. Physics runs tick by tick (``scene.control_dt`` each) until a decision trigger (issue item 4):
   a subtask outcome (tray update, bin, drop) or the onset of the warning gesture interrupt at
   once; the human's action ending (placed and landed, grasp failed, look-around back, walk-away
   arrived, warning held; idle has no end) stands for the change of the recognised action; else
   the same-action timeout (``task_config.same_action_timeout``). The decision then takes
   ``task_config.decision_latency`` while the physics runs on. A warning seen while the robot
   moves (grasp, point, graspPlanning) cancels its motion on the next tick.
3. Sensing (``fabric_jax.sim.sensing``): detection at the decision; the gesture is the
   highest-priority true gesture seen during the step (warning > grasp > looking > idle) passed
   once through the confusion model (accuracy ``scenario.recognition_accuracy``); the tray and
   bin sensors give the subtask outcome.

The loop over ticks is a ``lax.while_loop`` bounded by timeout + latency ticks: under ``vmap``
a batch runs as long as its slowest pair's step. Body poses at the decision (cube, hand, head,
effector; xyz + quaternion wxyz) go to ``StepLog.poses`` when ``scenario.log_poses``.

mujoco/mjx are imported only here and in ``scene``/``physics`` functions, never at
``import fabric_jax``.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp

from fabric_jax.humans import spec as hspec
from fabric_jax.sim import physics as P
from fabric_jax.sim import sensing as sens
from fabric_jax.sim.rollout import Resolution, Scenario
from fabric_jax.sim.scene import SceneConfig, load_scene
from fabric_jax.sim.tasks import TaskConfig

__all__ = ["MjxBackend", "backend_params", "step_ticks", "BODIES", "scene_params"]

BODIES = ("cube", "hand", "head", "effector")
_SUCCESS = hspec.state("GlobalSuccess")
_FAIL = hspec.state("GlobalFail")
_RECOVERY = hspec.state("Recovery")


@functools.lru_cache(maxsize=8)
def scene_params(scene: SceneConfig, task: TaskConfig):
    """The loaded MJX scene for a (scene, task) config pair (cached: built once per process)."""
    return load_scene(scene, task)


def backend_params(scenario: Scenario, env=None) -> dict:
    """Traced parameters of the mjx backend: the loaded scene and the world's ``EnvParams``
    (default: the scenario's, ``default_env_params``)."""
    from fabric_jax.sim.params import as_env_params

    return dict(scene=scene_params(scenario.scene, scenario.task_config), env=as_env_params(scenario, env))


def _sensing(env) -> sens.SensingParams:
    """The sensing thresholds of ``env`` (the confusion matrix is unused by the backend)."""
    n = len(sens.GESTURES)
    return sens.SensingParams(confusion=jnp.eye(n, dtype=jnp.float32), look_threshold=env.look_threshold,
                              warn_height=env.warn_height, approach_speed=env.approach_speed,
                              idle_speed=env.idle_speed)


def step_ticks(scenario: Scenario, env=None):
    """(timeout ticks, latency ticks) of one decision step; a step lasts at most their sum.

    From ``env`` (``EnvParams``, traced: int32 arrays) when given, else from the scenario's task
    config (Python ints)."""
    if env is not None:
        dt = scenario.scene.control_dt
        n_to = jnp.maximum(1, jnp.ceil(env.same_action_timeout / dt - 1e-6)).astype(jnp.int32)
        n_lat = jnp.maximum(0, jnp.ceil(env.decision_latency / dt - 1e-6)).astype(jnp.int32)
        return n_to, n_lat
    dt = scenario.scene.control_dt
    n_to = max(1, math.ceil(scenario.task_config.same_action_timeout / dt - 1e-6))
    n_lat = max(0, math.ceil(scenario.task_config.decision_latency / dt - 1e-6))
    return n_to, n_lat


def _poses(state: P.PhysState):
    d = state.data
    cube = jnp.concatenate([d.qpos[:3], jnp.asarray([1.0, 0.0, 0.0, 0.0], jnp.float32)])
    bodies = jnp.concatenate([d.mocap_pos, d.mocap_quat], axis=-1)  # hand, head, effector
    return jnp.concatenate([cube[None], bodies], axis=0).astype(jnp.float32)


class MjxBackend:
    """Backend protocol of ``fabric_jax.sim.rollout`` (task_context, init, resolve) over MJX."""

    name = "mjx"

    @staticmethod
    def task_context(bparams, scenario, expertise, fatigue):
        # fatigue already includes the history (1 - effective stamina): pass stamina 0 so that
        # the physical skills degrade with it directly; hand speed, placement accuracy and the
        # robot's skills follow the EnvParams (the same numbers as the event backend's)
        from fabric_jax.sim.event import hand_speed, human_accuracy

        env = bparams["env"]
        ev = env.event
        actors = P.actor_params_traced(expertise, 0.0, fatigue)
        slow = 1.0 + env.fatigue_slowdown * fatigue
        actors = dataclasses.replace(
            actors, human_hand_speed=(hand_speed(ev, expertise) / slow).astype(jnp.float32),
            human_p_correct=human_accuracy(ev, expertise, fatigue).astype(jnp.float32),
            robot_p_grasp=jnp.asarray(env.robot_grasp_success, jnp.float32),
            robot_p_correct=jnp.asarray(ev.robot_accuracy, jnp.float32))
        return dict(scene=bparams["scene"], sensing=_sensing(env), actors=actors, env=env)

    @staticmethod
    def init(key, ctx, scenario, task_index):
        s = P.env_reset(key, ctx["scene"], task_index)
        return dataclasses.replace(s, wait_limit=jnp.asarray(ctx["env"].event.wait_time, jnp.float32))

    @staticmethod
    def human_busy(env: P.PhysState):
        """The human holds the cube (carrying it to a tray; its MDP waits for the placement)."""
        return env.holder == P.HOLDER_HUMAN

    @staticmethod
    def resolve(keys, ctx, env: P.PhysState, r, h, hs_prev, hs, scenario, live):
        k_tick, _, _, k_conf = keys
        scene, sp = ctx["scene"], ctx["sensing"]
        cfg = scene.cfg
        dt = cfg.control_dt
        n_to, n_lat = step_ticks(scenario, ctx["env"])
        max_ticks = n_to + n_lat

        # --- commands ----------------------------------------------------------------------
        away = hs.s == _RECOVERY
        give_up = hs.s == _FAIL
        h_phys = jnp.where(away, P.H_WALK, jnp.where(give_up, P.H_IDLE, h)).astype(jnp.int32)
        cont_h = ((h_phys == env.h_action) & ~env.h_done) | (env.holder == P.HOLDER_HUMAN)
        h_cmd = jnp.where(cont_h, P.NO_CHANGE, h_phys).astype(jnp.int32)
        r = jnp.asarray(r, jnp.int32)
        cont_r = ((r == env.r_action) & ~env.r_done) | ((env.holder == P.HOLDER_ROBOT) & (r != P.R_CANCEL))
        r_cmd = jnp.where(cont_r, P.NO_CHANGE, r).astype(jnp.int32)
        actors = ctx["actors"]
        actors = dataclasses.replace(actors, human_p_grasp=jnp.where(hs.s == _SUCCESS, 1.0, 0.0).astype(jnp.float32))
        release = give_up & (env.holder == P.HOLDER_NONE)
        env = dataclasses.replace(env, belt_on=env.belt_on | release, waited=env.waited | release)
        # a freshly started human action whose own end is measured (for calibration)
        fresh = (h_cmd != P.NO_CHANGE) & (h_phys == h) & (hs_prev.s != _RECOVERY)
        warn0 = sens.true_observables(scene, env, sp)[3]

        def cond(c):
            return c["tick"] < c["end"]

        def body(c):
            k, key = jax.random.split(c["key"])
            first = c["tick"] == 0
            hc = jnp.where(first, h_cmd, P.NO_CHANGE)
            rc = jnp.where(c["cancel"], P.R_CANCEL, jnp.where(first, r_cmd, P.NO_CHANGE))
            s, ev = P.env_step(k, scene, actors, c["env"], hc, rc)
            true = sens.true_observables(scene, s, sp)
            warn = true[3]
            onset = warn & ~c["warn_prev"]
            moving = (s.r_action == P.R_GRASP) | (s.r_action == P.R_POINT) | (s.r_action == P.R_PLAN)
            outcome = ev.subtask_success | ev.subtask_fail
            in_flight = (s.holder == P.HOLDER_NONE) & (s.last_holder != P.HOLDER_NONE)
            own_end = (s.h_done & (s.h_action != P.H_IDLE) & (hs_prev.s != _RECOVERY) & ~in_flight
                       & (s.holder != P.HOLDER_HUMAN))
            own = own_end | (onset & (s.h_action == P.H_WARN)) | (outcome & (ev.placed_by == P.HOLDER_HUMAN))
            t_now = (c["tick"] + 1) * dt
            timeout = c["tick"] + 1 >= n_to
            trig = outcome | onset | own_end | timeout
            new_trig = trig & ~c["triggered"]
            end = jnp.where(new_trig, jnp.minimum(c["tick"] + 1 + n_lat, max_ticks), c["end"])
            adur = jnp.where(new_trig & own & ~timeout & fresh, t_now, c["adur"])
            return dict(
                tick=c["tick"] + 1, end=end, key=key, env=s, warn_prev=warn,
                cancel=warn & moving & ~c["cancel_sent"], cancel_sent=c["cancel_sent"] | (warn & moving),
                triggered=c["triggered"] | trig, adur=adur,
                gest=c["gest"] | true[1:5],
                sub_success=c["sub_success"] | ev.subtask_success, sub_fail=c["sub_fail"] | ev.subtask_fail,
                placed_by=jnp.where(outcome, ev.placed_by, c["placed_by"]),
                grasp_failed=c["grasp_failed"] | ev.human_grasp_failed,
            )

        f = jnp.asarray(False)
        c0 = dict(tick=jnp.int32(0), end=jnp.where(live, max_ticks, 0).astype(jnp.int32), key=k_tick, env=env,
                  warn_prev=warn0, cancel=f, cancel_sent=f, triggered=f, adur=jnp.float32(0.0),
                  gest=jnp.zeros(4, bool), sub_success=f, sub_fail=f, placed_by=jnp.int32(P.HOLDER_NONE),
                  grasp_failed=f)
        c = jax.lax.while_loop(cond, body, c0)
        s = c["env"]

        # --- sensing at the decision -----------------------------------------------------------
        from fabric_jax.sim.rollout import sense_flip

        detected = sens.true_observables(scene, s, sp)[0]
        true5 = jnp.concatenate([detected[None], c["gest"]])
        env_p = ctx["env"]
        obs5 = sense_flip(k_conf, true5, env_p.p_miss, env_p.p_false)
        placed_by = jnp.where(c["sub_success"] | c["sub_fail"], c["placed_by"], P.HOLDER_NONE).astype(jnp.int32)
        return Resolution(
            env=s, duration=c["tick"].astype(jnp.float32) * dt, obs5=obs5, sub_success=c["sub_success"],
            sub_fail=c["sub_fail"], placed_by=placed_by, placed_ok=c["sub_success"], action_duration=c["adur"],
            poses=_poses(s) if scenario.log_poses and scenario.log_steps else None,
            grasp_failed=c["grasp_failed"])
