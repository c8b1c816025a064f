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


def backend_params(scenario: Scenario) -> dict:
    """Traced parameters of the mjx backend: the loaded scene and the sensing parameters."""
    return dict(scene=scene_params(scenario.scene, scenario.task_config),
                sensing=sens.sensing_params(accuracy=float(scenario.recognition_accuracy)))


def step_ticks(scenario: Scenario) -> tuple[int, int]:
    """(timeout ticks, latency ticks) of one decision step; a step lasts at most their sum."""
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
        # the physical skills degrade with it directly
        actors = P.actor_params_traced(expertise, 0.0, fatigue)
        return dict(scene=bparams["scene"], sensing=bparams["sensing"], actors=actors)

    @staticmethod
    def init(key, ctx, scenario, task_index):
        return P.env_reset(key, ctx["scene"], task_index)

    @staticmethod
    def resolve(keys, ctx, env: P.PhysState, r, h, hs_prev, hs, scenario, live):
        k_tick, _, _, k_conf = keys
        scene, sp = ctx["scene"], ctx["sensing"]
        cfg = scene.cfg
        dt = cfg.control_dt
        n_to, n_lat = step_ticks(scenario)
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
            )

        f = jnp.asarray(False)
        c0 = dict(tick=jnp.int32(0), end=jnp.where(live, max_ticks, 0).astype(jnp.int32), key=k_tick, env=env,
                  warn_prev=warn0, cancel=f, cancel_sent=f, triggered=f, adur=jnp.float32(0.0),
                  gest=jnp.zeros(4, bool), sub_success=f, sub_fail=f, placed_by=jnp.int32(P.HOLDER_NONE))
        c = jax.lax.while_loop(cond, body, c0)
        s = c["env"]

        # --- sensing at the decision -----------------------------------------------------------
        detected = sens.true_observables(scene, s, sp)[0]
        look, grasp, warn, idle = (c["gest"][i] for i in range(4))
        label = jnp.where(idle, 4, 0)
        label = jnp.where(look, 1, label)
        label = jnp.where(grasp, 2, label)
        label = jnp.where(warn, 3, label).astype(jnp.int32)
        gest = sens.recognise(k_conf, label, detected, sp)
        obs5 = jnp.concatenate([detected[None], gest])
        placed_by = jnp.where(c["sub_success"] | c["sub_fail"], c["placed_by"], P.HOLDER_NONE).astype(jnp.int32)
        return Resolution(
            env=s, duration=c["tick"].astype(jnp.float32) * dt, obs5=obs5, sub_success=c["sub_success"],
            sub_fail=c["sub_fail"], placed_by=placed_by, placed_ok=c["sub_success"], action_duration=c["adur"],
            poses=_poses(s) if scenario.log_poses and scenario.log_steps else None)
