"""The MJX backend: the conveyor scene's physics decides how long a decision step lasts and what
happens in it (``Scenario(backend="mjx")``; used through ``rollout`` / ``rollout_pairs`` /
``run_task``, which share their decision-step scan with the event backend).

One decision step (``MjxBackend.resolve``), after the robot chose ``r`` and the human MDP chose
``h`` (and moved to its next state ``s'``):

1. Commands. The human's MDP action becomes the hand/head controller's target
   (``physics.env_step``); a human in Recovery stays away (walkAway), a human in GlobalFail
   gives up (idles; with ``task_config.give_up_fails`` the belt runs the cube off into the bin at
   once, else the cube waits for the robot or its run-off); a human or robot holding the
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

``rollout_pairs_parallel`` runs the tasks of every pair side by side instead of one after another
(rounds until each pair's chain of human histories is settled; the same logs as ``rollout_pairs``):
the sequential depth falls from n_tasks tasks to a few rounds, the width grows n_tasks-fold.

mujoco/mjx are imported only here and in ``scene``/``physics`` functions, never at
``import fabric_jax``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax.humans import spec as hspec
from fabric_jax.sim import physics as P
from fabric_jax.sim import sensing as sens
from fabric_jax.sim.event import unstored_grasp
from fabric_jax.sim.rollout import Resolution, Scenario
from fabric_jax.sim.scene import SceneConfig, load_scene
from fabric_jax.sim.tasks import TaskConfig

__all__ = ["MjxBackend", "backend_params", "step_ticks", "BODIES", "scene_params", "rollout_pairs_parallel",
           "sequential_tick_counts"]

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
    cube = jnp.concatenate([state.data.qpos[:3], jnp.asarray([1.0, 0.0, 0.0, 0.0], jnp.float32)])
    bodies = jnp.concatenate([state.mocap_pos, state.mocap_quat], axis=-1)  # hand, head, effector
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
        # the belt runs a given-up cube off at once only where the task rules say so (give_up_fails)
        release = give_up & (env.holder == P.HOLDER_NONE) & scenario.task_config.give_up_fails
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
        # the 6-bit code's grasp outcome: the physics' failed grip; with the original sampler's R1
        # (Rules.sense_unstored_grasp_fails) every grasp that does not store the package reads failed, as in the
        # event backend (sim.event.unstored_grasp). Its R2 and R3 are not applied here: MJX reads the
        # looking / grasp / warning / idle bits off the hand and head over the step's ticks, not off action labels
        rules = scenario.human_config.rules
        grasp_failed = c["grasp_failed"]
        if rules.sense_unstored_grasp_fails:  # only with mc_sampler (Rules checks)
            grasp_failed = grasp_failed | unstored_grasp(h_phys, hs.s)
        return Resolution(
            env=s, duration=c["tick"].astype(jnp.float32) * dt, obs5=obs5, sub_success=c["sub_success"],
            sub_fail=c["sub_fail"], placed_by=placed_by, placed_ok=c["sub_success"], action_duration=c["adur"],
            poses=_poses(s) if scenario.log_poses and scenario.log_steps else None,
            grasp_failed=grasp_failed)


# ----------------------------------------------------------------------------------------------
# Tasks side by side: the sequential depth of a pair cut from n_tasks tasks to a few rounds


def _exclusive_cumsum(x):
    """(P, N) int -> (P, N): sum of x[:, :i] at column i."""
    c = np.cumsum(x, axis=1)
    return np.concatenate([np.zeros_like(c[:, :1]), c[:, :-1]], axis=1)


_BAND = 8  # the widest band of speculative n_r values around a task's implied one


def _items_impl(keys, robot_policies, humans, pid, tid, task_index, k_t, n_r, bparams, scenario):
    """Independent tasks, one per item (all (M,)): returns (StepLog, TaskLog, interfered (M,))."""
    from fabric_jax.humans.model import initial_state
    from fabric_jax.sim.rollout import StepLog, index_humans, run_task

    def one(k, p, t, ti, kt, nr):
        rp = jax.tree_util.tree_map(lambda x: x[p], robot_policies)
        hist0 = initial_state().replace(k_t=kt, n_r=nr)
        hist, steps, tl = run_task(k, rp, index_humans(humans, t), hist0, bparams, scenario, ti)
        if not scenario.log_steps:  # as rollout_pairs keeps them, plus the step durations
            steps = StepLog(valid=steps.valid, obs=None, code9=steps.code9, code6=steps.code6,
                            obs_class=steps.obs_class, robot_action=steps.robot_action, human_action=None,
                            human_state=None, true_state=None, belief=None, reward=None,
                            duration=steps.duration, subtask=None, placed_by=None, placed_ok=None,
                            action_duration=None, poses=None)
        tl = tl._replace(policy_id=p, type_id=t)
        return steps, tl, (hist.n_r - nr).astype(jnp.int32)

    return jax.vmap(one)(keys, pid, tid, task_index, k_t, n_r)


_items_jit = jax.jit(_items_impl, static_argnames=("scenario",))


def _steps_ticks(steps, dt):
    """int (M, max_steps): control ticks each decision step ran (0 for padding)."""
    return np.rint(np.asarray(steps.duration) / dt).astype(np.int64) * np.asarray(steps.valid)


def sequential_tick_counts(steps, dt: float, n_substeps: int) -> dict:
    """Tick counts of a ``rollout_pairs`` run (the sequential scan over tasks).

    steps: a StepLog with durations, shapes (n_pairs, n_tasks, max_steps). Under ``vmap`` the
    while-loop of decision step s of task t runs as long as the longest pair's step, so the
    sequential depth is ``dependent_ticks`` = sum over (t, s) of the max over pairs; ``useful``
    counts the ticks each pair's steps needed.
    """
    ticks = _steps_ticks(steps, dt)
    dep = int(ticks.max(axis=0).sum())
    n_pairs = ticks.shape[0]
    return dict(useful_ticks=int(ticks.sum()), dependent_ticks=dep, executed_ticks_per_round=[dep],
                executed_physics_steps=dep * n_pairs * n_substeps, useful_physics_steps=int(ticks.sum()) * n_substeps,
                rounds=1)


def rollout_pairs_parallel(key, robot_policies, traits, policy_ids, type_ids, scenario: Scenario,
                           env_params=None, *, max_rounds: int | None = None, small_fraction: float = 0.125,
                           count: bool = True, check_fixed_point: bool = True, guess="robot",
                           verbose: bool = False):
    """``rollout_pairs`` with the tasks of every pair run side by side: the same logs, less depth.

    The tasks of a pair depend on each other only through the human's history at the task start:
    ``k_t`` (the task's index, known) and ``n_r`` (the earlier tasks in which the robot grasped).
    A task's result is a function of (its PRNG key, which is ``rollout_pairs``'s split, and its
    ``n_r``), so results are kept per (task, n_r). Each round runs, in one batch, tasks at
    ``n_r`` values not run before; then every pair's chain is walked on the host from task 0
    (n_r = 0), each task's interference giving the next task's n_r, up to the first task whose
    (task, n_r) has no result yet. The first such task of a pair is run at its exact n_r; the
    later ones at the n_r the latest results imply (round 1: ``guess``), widened to a band of
    neighbouring n_r values as far as the batch has room (speculation: a band that holds the
    true n_r settles the task in the same round). Every round settles at least one more task per
    unsettled pair, so at most ``n_tasks`` rounds are needed (a handful in practice); when all
    chains are settled the logs are exactly ``rollout_pairs``'s.

    guess: the interferences round 1 assumes: ``"robot"`` (default: in every task unless the pair
    has no robot), ``"none"`` (n_r = 0), or a bool array (n_pairs, n_tasks). Batches are padded to
    one of two widths (``small_fraction`` of all tasks, or all of them): at most two compiles.
    verbose: a line per round on stderr (tasks run, width, band, seconds).
    max_rounds (default n_tasks + 1): reaching it unsettled raises ``RuntimeError``, or with
    ``check_fixed_point=False`` returns the chains as far as known, unsettled tasks at their latest
    run (``info["converged"]`` False).

    Returns ``(StepLog, TaskLog, info)`` with leading axes (n_pairs, n_tasks[, max_steps]) as
    numpy arrays (with ``scenario.log_steps=False`` the step durations are kept too). ``info``:
    rounds, tasks run and batch width per round, ``settled`` (tasks settled after each round),
    converged, ``compile_s`` (ahead-of-time compiles,
    the first call per width), ``round_s`` (device time of each round), and (``count``) tick counts:
    ``useful_ticks`` (ticks the settled steps needed), ``executed_ticks_per_round`` (per round, the
    sum over decision steps of the batch's longest step: the while-loop's trip counts),
    ``max_task_ticks`` (per round, the longest task's ticks: the depth of a loop over ticks that
    decided inside it),
    ``dependent_ticks`` (their sum: the sequential depth), executed / useful physics steps.
    """
    from fabric_jax.humans.model import TableType
    from fabric_jax.sim.rollout import check_batch
    from fabric_jax.sim.rollout import backend_params as rollout_backend_params

    check_batch(robot_policies, traits, policy_ids, type_ids)
    if not 0.0 < small_fraction <= 1.0:
        raise ValueError(f"rollout_pairs_parallel: small_fraction must be in (0, 1], got {small_fraction!r}")
    bparams = rollout_backend_params(scenario, env_params)
    humans = traits if isinstance(traits, TableType) else jnp.asarray(traits, jnp.float32)
    pid = np.asarray(policy_ids, np.int32)
    tid = np.asarray(type_ids, np.int32)
    P_, N = len(pid), scenario.n_tasks
    M = P_ * N
    pair_keys = jax.random.split(key, P_)
    keys = jax.vmap(lambda k: jax.random.split(k, N))(pair_keys)
    keys = keys.reshape((M,) + keys.shape[2:])  # typed keys (M,), raw uint32 ones (M, 2)
    task_ids = np.asarray(scenario.task_ids, np.int32)
    f_pid = np.repeat(pid, N)
    f_tid = np.repeat(tid, N)
    f_task = np.tile(task_ids[np.arange(N) % len(task_ids)], P_)
    f_kt = np.tile(np.arange(N, dtype=np.int32), P_)
    dt = scenario.scene.control_dt
    small = max(1, math.ceil(small_fraction * M))
    max_rounds = N + 1 if max_rounds is None else max_rounds

    if isinstance(guess, str):
        if guess not in ("robot", "none"):
            raise ValueError(f"rollout_pairs_parallel: guess must be 'robot', 'none' or a bool array, got {guess!r}")
        from fabric_jax.sim import controllers as ctl

        kinds = np.asarray(robot_policies.kind)[pid]
        g = np.broadcast_to(((kinds != ctl.NONE) if guess == "robot" else np.zeros(P_, bool))[:, None], (P_, N))
    else:
        g = np.asarray(guess, bool)
        if g.shape != (P_, N):
            raise ValueError(f"rollout_pairs_parallel: guess of shape {g.shape} (expected ({P_}, {N}))")
    latest_inter = g.astype(np.int64).reshape(M)  # each task's interference at its latest run

    chunks = []  # (steps, tasks, inter) of each round, numpy
    cache = {}  # (item, n_r) -> (round, row)
    last_run = {}  # item -> (round, row) of its latest run
    info = dict(rounds=0, tasks_run=[], widths=[], settled=[], converged=True, compile_s=0.0, round_s=[])
    exec_ticks = []

    def walk():
        """Settled chain per pair: (settled (M,) bool, n_r (M,) of settled items, first miss per pair, n_r there)."""
        settled = np.zeros(M, bool)
        n_r_at = np.zeros(M, np.int64)
        miss = np.full(P_, N, np.int64)
        miss_nr = np.zeros(P_, np.int64)
        for p_ in range(P_):
            nr = 0
            for i_ in range(N):
                it = p_ * N + i_
                hit = cache.get((it, nr))
                if hit is None:
                    miss[p_], miss_nr[p_] = i_, nr
                    break
                settled[it] = True
                n_r_at[it] = nr
                nr += int(chunks[hit[0]][2][hit[1]])
        return settled, n_r_at, miss, miss_nr

    def plan(miss, miss_nr):
        """Items and n_r values of the next round: per unsettled pair its first miss exactly, the
        later tasks in a band around the n_r the latest results imply, as wide as the batch allows."""
        centre, lo, hi, first = [], [], [], []
        for p_ in range(P_):
            f = int(miss[p_])
            if f >= N:
                continue
            nr = int(miss_nr[p_])
            for i_ in range(f, N):
                it = p_ * N + i_
                centre.append(nr)
                lo.append(int(miss_nr[p_]))
                hi.append(int(miss_nr[p_]) + (i_ - f))
                first.append(it)
                hit = cache.get((it, nr))
                nr += int(chunks[hit[0]][2][hit[1]]) if hit is not None else int(latest_inter[it])
        items = np.asarray(first, np.int64)
        centre, lo, hi = (np.asarray(x, np.int64) for x in (centre, lo, hi))
        pos = items % N - np.repeat(miss[miss < N], N - miss[miss < N])  # place in the unsettled suffix
        done_keys = np.fromiter((it * (N + 1) + v for it, v in cache), np.int64, len(cache))
        off = np.concatenate([[0], np.stack([-np.arange(1, _BAND + 1), np.arange(1, _BAND + 1)], 1).ravel()])
        v = centre[:, None] + off[None, :]
        ok = (v >= lo[:, None]) & (v <= hi[:, None])
        ok &= ~np.isin(items[:, None] * (N + 1) + v, done_keys)
        # rounds cost depth, width is cheap: the full width unless every candidate fits the small one
        width = small if int(ok.sum()) <= small else M
        # fill the batch: the band centres first (nearest the chain's start first), then ever wider
        order = np.lexsort((np.broadcast_to(pos[:, None], v.shape).ravel(),
                            np.broadcast_to(np.abs(off)[None, :], v.shape).ravel()))
        flat_ok = ok.ravel()[order]
        take = order[flat_ok][:width]
        its = np.broadcast_to(items[:, None], v.shape).ravel()[take]
        nrs = v.ravel()[take]
        band = int(np.abs(np.broadcast_to(off[None, :], v.shape).ravel()[take]).max()) if take.size else 0
        return its, nrs, width, band

    compiled_widths = set()

    def run(idx, n_r, width):
        pad = np.concatenate([idx, np.full(width - len(idx), idx[0], idx.dtype)])
        nr = np.concatenate([n_r, np.full(width - len(idx), n_r[0], n_r.dtype)])
        args = (keys[pad], robot_policies, humans, jnp.asarray(f_pid[pad]), jnp.asarray(f_tid[pad]),
                jnp.asarray(f_task[pad]), jnp.asarray(f_kt[pad]), jnp.asarray(nr, jnp.int32), bparams, scenario)
        if width not in compiled_widths:  # compile ahead (fills jit's cache) so that rounds time the runs
            t0 = time.perf_counter()
            _items_jit.lower(*args).compile()
            info["compile_s"] += time.perf_counter() - t0
            compiled_widths.add(width)
        t0 = time.perf_counter()
        out = jax.block_until_ready(_items_jit(*args))
        info["round_s"].append(time.perf_counter() - t0)
        return jax.tree_util.tree_map(lambda x: np.asarray(x)[: len(idx)], out)

    # round 1: every task at the guessed history
    miss = np.zeros(P_, np.int64)
    miss_nr = np.zeros(P_, np.int64)
    first_round = True
    while True:
        if first_round:
            idx = np.arange(M)
            nrs = _exclusive_cumsum(g.astype(np.int64)).reshape(M)
            width, band = M, 0
            first_round = False
        else:
            settled, n_r_at, miss, miss_nr = walk()
            info["settled"].append(int(settled.sum()))
            if settled.all():
                break
            if info["rounds"] >= max_rounds:
                if not check_fixed_point:
                    info["converged"] = False
                    break
                raise RuntimeError(f"rollout_pairs_parallel: not settled after {max_rounds} rounds "
                                   f"({int((~settled).sum())} tasks)")
            idx, nrs, width, band = plan(miss, miss_nr)
        out = run(idx, nrs, width)
        r = len(chunks)
        chunks.append(out)
        for row, (it, v) in enumerate(zip(idx.tolist(), nrs.tolist())):
            cache[(it, v)] = (r, row)
        # each task's latest interference: its run at the band's centre (the first of its rows)
        latest_inter[idx[::-1]] = out[2][::-1]
        last_run.update({it: (r, row) for row, it in enumerate(idx.tolist())})
        info["rounds"] += 1
        info["tasks_run"].append(int(len(idx)))
        info["widths"].append(int(width))
        info.setdefault("bands", []).append(int(band))
        if verbose:
            import sys

            print(f"rollout_pairs_parallel: round {info['rounds']}: {len(idx)} tasks, width {width}, band {band}, "
                  f"{info['round_s'][-1]:.2f} s (compiles so far {info['compile_s']:.1f} s)", file=sys.stderr, flush=True)
        if count:
            t_round = _steps_ticks(out[0], dt)
            exec_ticks.append(int(t_round.max(axis=0).sum()))
            info.setdefault("max_task_ticks", []).append(int(t_round.sum(axis=1).max()))

    # assemble: each task's settled run (or, unsettled, its latest run)
    settled, n_r_at, _, _ = walk()
    src_round = np.zeros(M, np.int64)
    src_row = np.zeros(M, np.int64)
    for it in range(M):
        hit = cache.get((it, int(n_r_at[it]))) if settled[it] else None
        if hit is None:  # unsettled: the item's latest run
            hit = last_run[it]
        src_round[it], src_row[it] = hit

    def gather(*leaves):
        if leaves[0] is None:
            return None
        out = np.empty((M,) + leaves[0].shape[1:], leaves[0].dtype)
        for r, leaf in enumerate(leaves):
            sel = src_round == r
            out[sel] = leaf[src_row[sel]]
        return out

    steps = jax.tree_util.tree_map(gather, *[c[0] for c in chunks], is_leaf=lambda x: x is None)
    tasks = jax.tree_util.tree_map(gather, *[c[1] for c in chunks], is_leaf=lambda x: x is None)
    if count:
        ticks = _steps_ticks(steps, dt)
        info.update(useful_ticks=int(ticks.sum()), executed_ticks_per_round=exec_ticks,
                    dependent_ticks=int(sum(exec_ticks)),
                    executed_physics_steps=int(sum(e * w for e, w in zip(exec_ticks, info["widths"])))
                    * scenario.scene.n_substeps,
                    useful_physics_steps=int(ticks.sum()) * scenario.scene.n_substeps)
    shape = lambda x: None if x is None else x.reshape((P_, N) + x.shape[1:])
    steps = jax.tree_util.tree_map(shape, steps, is_leaf=lambda x: x is None)
    tasks = jax.tree_util.tree_map(shape, tasks, is_leaf=lambda x: x is None)
    return steps, tasks, info
