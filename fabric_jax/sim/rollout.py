"""Batched rollouts of (robot policy × human type × seed) pairs over sequential tasks.

``rollout(key, robot_policies, human_types, scenario, env_params=p)`` runs every pair through
``scenario.n_tasks`` tasks as one jitted program: ``vmap`` over pairs, ``lax.scan``
over tasks (the human's history k_t, n_r carried across them, the human's MDP
re-blended and re-solved at each task boundary) and over decision steps inside a task.

One decision step:

1. the robot acts from its controller (``sim.controllers``): A-POMDP belief + alpha
   vectors, reactive triggers, or no robot;
2. the human acts and moves (``humans.human_step``: the robot's action rules first,
   then the type's noisy policy);
3. the environment resolves the step (``scenario.backend``: an object with ``task_context``,
   ``init`` and ``resolve`` returning a ``Resolution``; the scan, vmap, rewards, belief update and
   counters below are shared). ``"event"`` (``EventBackend``): a robot grasp picks the cube up
   and carries it for the take-over's duration (possibly over several decision steps; the
   human's warning or the robot's cancel stops it), then places it (right tray with
   ``robot_accuracy``); a human grasp that reaches GlobalSuccess takes the cube and places it
   when the grasp action's duration is over (right tray with a probability following expertise
   and fatigue; the human's MDP waits while it carries); a cube nobody holds waiting past the
   belt's wait time fails the subtask, and so does the human giving up (GlobalFail) where the
   task rules say so (``TaskConfig.give_up_fails``: the simulation study; in the user study the
   cube waits for the robot). The step
   lasts until the next decision trigger: the action's end, a tray update or warning
   (interrupts), or the same-action timeout, plus the decision latency. ``"mjx"``
   (``fabric_jax.sim.mjx_backend``, imported on first use): the conveyor scene's physics runs
   tick by tick until the trigger and decides durations and outcomes, sensing reads the
   observables off the physical state;
4. sensing: the 9 observables from what happened. The event backend reads the human's
   action as the original's simulated sensing did: graspAttempt -> detected + grasp attempt,
   lookAround -> detected + looking around + idle (the hands rest), idle -> detected + idle,
   warnRobot -> detected + warning, walkAway (or a human in Recovery) -> not detected (a
   look-around while away still sets looking around). Every sensed observable is then flipped
   independently (``EnvParams.p_miss`` / ``p_false``); gestures of an undetected human are not
   reported. Then the 9-bit code, the A-POMDP observation class and the 6-bit ABPS code (the
   grasp's true outcome, the human MDP moving to FailedToGrasp, gives "grasp failed"). With the
   original's sampler its sensing rules (``humans.model.Rules.sense_*``, on in ``MC_SAMPLER_RULES``;
   ``sim.event.true_observables``, ``sensed_grasp_failed``): R1 a grasp that does not store the package
   reads failed, R2 a warning right after a look around / a grasp keeps its looking / grasp bits (the
   backend's state carries the package's previous action), R3 a grasp in the step the package ends
   unstored reads detected + idle;
5. the team reward (+6 subtask success, -6 failure, -3 per warning), discounted per
   decision step inside the task: U = sum_t gamma^t r_t (``EnvParams.gamma``);
6. the robot updates its belief (reset to b0 when a new cube arrives).

A task ends at ``global_success`` successes, ``global_fail`` failures, after
``n_subtasks`` subtasks, or after ``max_steps`` decision steps (then it counts as
failed and ``truncated`` is set).

Static and traced parameters: ``Scenario`` fixes shapes and programs (one compile per
scenario); ``EnvParams`` (``fabric_jax.sim.params``) carries the world's numbers (discount,
sensing noise per observable, trigger timeout and latency, durations and their dependence on
expertise and fatigue, placement accuracies, robot success, belt wait, MJX sensing thresholds)
as a traced pytree: pass ``env_params=`` to ``rollout`` / ``rollout_pairs`` / ``run_task``, or
vmap over a batch of them (``fabric_jax.sim.study``). ``Scenario.gamma`` and
``Scenario.recognition_accuracy`` only set the defaults (``default_env_params(scenario)``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import jitcache
from fabric_jax.humans import spec as hspec
from fabric_jax.humans.model import (HumanConfig, HumanState, TableType, ground_truth, human_step, initial_state,
                                     make_params, next_task, start_task)
from fabric_jax.models import observations as obsmod
from fabric_jax.sim import controllers as ctl
from fabric_jax.sim.event import EventParams, human_accuracy, sample_duration, sample_robot_duration
from fabric_jax.sim.event import sensed_grasp_failed
from fabric_jax.sim.event import true_observables as event_true_observables  # sensing.true_observables: MJX's
from fabric_jax.sim.params import EnvParams, as_env_params
from fabric_jax.sim.scene import SceneConfig
from fabric_jax.sim.tasks import TaskConfig, default_task_config

__all__ = ["Scenario", "ScenarioError", "StepLog", "TaskLog", "rollout", "rollout_pairs",
           "pair_grid", "run_task", "n_humans", "index_humans", "backend_params", "get_backend", "Resolution",
           "EventBackend", "TEAM_SUCCESS", "TEAM_FAIL", "TEAM_WARNING", "sense_flip", "task_traits",
           "rollout_traced", "check_batch"]

TEAM_SUCCESS, TEAM_FAIL, TEAM_WARNING = 6.0, -6.0, -3.0

_GA, _LOOK, _IDLE, _WALK, _WARN = (hspec.action(a) for a in hspec.HUMAN_ACTIONS)
_SUCCESS = hspec.state("GlobalSuccess")
_FAIL = hspec.state("GlobalFail")
_RECOVERY = hspec.state("Recovery")
_TASKHUMAN = hspec.state("TaskHuman")
_TIRED = hspec.state("Tired")


class ScenarioError(ValueError):
    """A scenario is invalid; the message names the field."""


@dataclasses.dataclass(frozen=True)
class Scenario:
    """Static description of a rollout (hashable: one compile per scenario).

    n_tasks: tasks per pair; max_steps: decision steps per task (static array size);
    gamma, recognition_accuracy: only the defaults of the traced ``EnvParams``
    (``default_env_params(scenario)``); a rollout given ``env_params`` uses those instead;
    task_ids: which task rules (index into ``task_config``) each task uses, cycled;
    obs_model: "user_study" | "simulation" (the A-POMDP's observation alphabet);
    backend: "event" | "mjx"; log_steps: keep the per-step log (else only codes and masks);
    scene: the conveyor scene (``SceneConfig``) the mjx backend simulates (its tray count must
    match ``task_config``); log_poses: the mjx backend logs the bodies' poses at every decision;
    setting: the study setting ("user_study" | "simulation_study") whose default world a rollout
    uses when given no ``env_params`` (``fabric_jax.sim.study.setting_env_params``).
    """

    n_tasks: int = 10
    max_steps: int = 64
    gamma: float = 0.98
    recognition_accuracy: float = 0.9
    task_config: TaskConfig = dataclasses.field(default_factory=default_task_config)
    task_ids: tuple[int, ...] = (0,)
    obs_model: str = "user_study"
    backend: str = "event"
    human_config: HumanConfig = HumanConfig()
    log_steps: bool = True
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    log_poses: bool = True
    setting: str = "user_study"

    def __post_init__(self):
        self.validate()

    def validate(self):
        def bad(field, msg):
            raise ScenarioError(f"Scenario: field '{field}': {msg}")

        for f in ("n_tasks", "max_steps"):
            v = getattr(self, f)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                bad(f, f"must be a positive integer, got {v!r}")
        if not (0.0 < self.gamma <= 1.0):
            bad("gamma", f"must be in (0, 1], got {self.gamma!r}")
        if not (0.0 <= self.recognition_accuracy <= 1.0):
            bad("recognition_accuracy", f"must be in [0, 1], got {self.recognition_accuracy!r}")
        if not self.task_ids:
            bad("task_ids", "needs at least one task")
        for i, t in enumerate(self.task_ids):
            if not (0 <= t < self.task_config.n_tasks):
                bad(f"task_ids[{i}]", f"unknown task index {t} (the task config has {self.task_config.n_tasks})")
        if self.obs_model not in obsmod.MODELS:
            bad("obs_model", f"unknown {self.obs_model!r} (expected one of {obsmod.MODELS})")
        if self.setting not in ("user_study", "simulation_study"):
            bad("setting", f"unknown {self.setting!r} (expected 'user_study' or 'simulation_study')")
        if self.backend not in ("event", "mjx"):
            bad("backend", f"unknown {self.backend!r} (expected 'event' or 'mjx')")
        if not isinstance(self.task_config, TaskConfig):
            bad("task_config", f"must be a TaskConfig, got {type(self.task_config).__name__}")
        if not isinstance(self.scene, SceneConfig):
            bad("scene", f"must be a SceneConfig, got {type(self.scene).__name__}")
        if self.backend == "mjx":
            if self.scene.n_trays != self.task_config.n_trays:
                bad("scene.tray_x", f"{self.scene.n_trays} trays in the scene, the task config names "
                                    f"{self.task_config.n_trays} ({self.task_config.trays})")
            if self.task_config.same_action_timeout < self.scene.control_dt:
                bad("task_config.same_action_timeout",
                    f"{self.task_config.same_action_timeout} s is shorter than one control tick "
                    f"({self.scene.control_dt} s)")
            ticks = math.ceil((self.task_config.same_action_timeout + self.task_config.decision_latency)
                              / self.scene.control_dt)
            if ticks > 10_000:
                bad("task_config.same_action_timeout", f"{ticks} control ticks per decision step (max 10000)")


class StepLog(NamedTuple):
    """Per decision step, shapes (..., n_tasks, max_steps[, ...])."""

    valid: Any  # bool: a real step (not padding after the task ended)
    obs: Any  # (9,) bool observables after recognition noise
    code9: Any  # int32
    code6: Any  # int32
    obs_class: Any  # int32
    robot_action: Any  # kept also when log_steps=False
    human_action: Any
    human_state: Any  # true human state after the step
    true_state: Any  # ground-truth A-POMDP state after the step
    belief: Any  # (S,) robot belief after the update
    reward: Any  # team reward of the step (undiscounted)
    duration: Any  # seconds
    subtask: Any  # index of the subtask the step belongs to
    placed_by: Any = None  # int32: who placed a cube this step (0 nobody, 1 human, 2 robot)
    placed_ok: Any = None  # bool: a cube placed this step landed in the rule's tray
    action_duration: Any = None  # s the human's action took when it started and ended in the step, else 0
    poses: Any = None  # (n_bodies, 7) body poses at the decision (mjx backend only; else None)


class TaskLog(NamedTuple):
    """Per task, shapes (..., n_tasks)."""

    utility: Any  # discounted team reward U
    task_success: Any  # bool: global success reached
    success_rate: Any  # successful subtasks / subtasks done
    human_success_rate: Any  # human's right-tray placements / human's placement attempts
    human_contribution: Any  # human's successes / all successes
    efficiency: Any  # success_rate × human_contribution
    warnings: Any
    duration: Any  # seconds
    n_steps: Any
    n_subtasks: Any
    estimation_accuracy: Any  # fraction of steps where argmax belief == ground truth
    truncated: Any  # hit max_steps
    recovered: Any  # zero-probability observations recovered by the belief update
    policy_id: Any
    type_id: Any
    expertise: Any = None  # the type's effective expertise in the task (drives speed and accuracy)
    fatigue: Any = None  # 1 - effective stamina in the task


class Resolution(NamedTuple):
    """What a backend's ``resolve`` reports for one decision step (scalars unless noted).

    env: the backend's state after the step; duration: seconds until the next decision (trigger
    + latency); obs5: (5,) bool sensed detected / looking / grasp / warning / idle (gestures after
    recognition); sub_success / sub_fail: the subtask ended this step; placed_by: HOLDER code of
    whoever placed the cube this step (0 none, 1 human, 2 robot); placed_ok: it landed in the
    rule's tray; action_duration: s the human's action took when it started and finished within
    the step (0 where it was cut by a trigger, continued, or not measured); poses: (n_bodies, 7)
    body poses at the decision (xyz + quaternion wxyz) or None; true5: (5,) bool the same observables
    before recognition (None: not known). The simulation study's 6-bit ABPS code is built from ``true5``
    where known: the original's task manager recorded the human's real observables for its ABPS models,
    the robot saw the noisy ones.
    """

    env: Any
    duration: Any
    obs5: Any
    sub_success: Any
    sub_fail: Any
    placed_by: Any
    placed_ok: Any
    action_duration: Any
    poses: Any = None
    grasp_failed: Any = None  # bool: the human's grasp attempt of this step failed (None: unknown)
    true5: Any = None  # (5,) bool: obs5 before recognition (None: unknown)


class _Step(NamedTuple):
    hs: HumanState
    rs: ctl.RobotState
    env: Any  # backend state (event: time the cube has waited; mjx: PhysState)
    subtask: Any
    n_succ: Any
    n_fail: Any
    h_attempts: Any
    h_succ: Any
    warnings: Any
    t_total: Any
    utility: Any
    disc: Any
    done: Any
    last_warn: Any
    last_detected: Any
    est_hits: Any
    n_steps: Any


def sense_flip(key, true5, p_miss, p_false):
    """bool (5,): the sensed detected / looking / grasp / warning / idle observables.

    Each true observable is missed with ``p_miss[i]``, each false one reported with
    ``p_false[i]``, independently; grasp, warning and idle of an undetected human are not
    reported (looking around may be: the head is seen turning while the body is away).
    """
    u = jax.random.uniform(key, (5,))
    true5 = jnp.asarray(true5, bool)
    out = jnp.where(true5, u >= p_miss, u < p_false)
    det = out[0]
    return out.at[2:].set(out[2:] & det)


class EventBackend:
    """Durations and outcomes drawn from ``EventParams`` (see ``fabric_jax.sim.event``).

    bparams: ``EnvParams``. State: dict(wait = s the current cube has waited, carry = s the human
    still needs to finish a placement in progress, 0 when not carrying, away = the human walked away and is
    still out of range: ``fabric_jax.sim.event.true_observables``; prev_h / prev_failed = the package's previous
    human action, -1 at its start, and its grasp-failed flag, for the sampler's sensing rule R2). A human grasp that
    reaches GlobalSuccess takes the cube; the placement completes when the grasp action's
    duration is over: a placement longer than the same-action timeout spans several decision
    steps, during which the human goes on carrying (sensed: detected + grasp; the robot cannot
    take a held cube and the belt cannot run it off). A robot grasp picks the cube up (with
    ``robot_grasp_success``) and carries it for the take-over's duration (``rcarry`` s left),
    possibly across decision steps while the human goes on acting; the human's warning or the
    robot's cancel stops it (the cube stays), as in the MJX backend. With the original's sampler and
    ``Rules.takeover_ends_on_human_success``, a human grasp reaching GlobalSuccess during a take-over
    ends it at once, the robot storing the cube.
    """

    name = "event"

    @staticmethod
    def task_context(bparams: EnvParams, scenario, expertise, fatigue):
        ev = bparams.event
        return dict(env=bparams, ev=ev, expertise=expertise, fatigue=fatigue,
                    p_correct=human_accuracy(ev, expertise, fatigue))

    @staticmethod
    def init(key, ctx, scenario, task_index):
        return dict(wait=jnp.float32(0), carry=jnp.float32(0), rcarry=jnp.float32(0), away=jnp.bool_(False),
                    prev_h=jnp.int32(-1), prev_failed=jnp.bool_(False))

    @staticmethod
    def human_busy(env):
        """The human is carrying the cube to a tray (its MDP waits for the placement)."""
        return env["carry"] > 0

    @staticmethod
    def resolve(keys, ctx, env, r, h, hs_prev, hs, scenario, live):
        k_d, k_r, k_place, k_conf = keys
        envp, ev, expertise = ctx["env"], ctx["ev"], ctx["expertise"]
        k_place, k_rg = jax.random.split(k_place)
        # a human who gave up idles, as the MJX hand does: its MDP action takes no grasp, gesture or warning time
        gave_up = hs.s == _FAIL
        h = jnp.where(gave_up, _IDLE, h)
        warned = h == _WARN
        timeout = envp.same_action_timeout
        # fatigue slows the hand (like the MJX hand speed): durations scale by slow ** speed_exponent
        slow = (1.0 + envp.fatigue_slowdown * ctx["fatigue"]) ** ev.speed_exponent[h]
        carrying = env["carry"] > 0
        d_raw = sample_duration(k_d, ev, h, expertise) * slow
        d_need = jnp.where(carrying, env["carry"], d_raw)
        d_h = jnp.minimum(d_need, timeout)
        # the robot's take-over: it picks the cube up (robot_grasp_success) and carries it for its
        # duration; the human goes on acting meanwhile, and a warning (or the robot's cancel) stops it
        r_going = env["rcarry"] > 0
        r_start = (r == ctl.GRASP) & ~r_going & ~carrying & ~warned & (jax.random.uniform(k_rg) < envp.robot_grasp_success)
        r_need = jnp.where(r_going, env["rcarry"], sample_robot_duration(k_r, ev))
        r_active = (r_going | r_start) & ~warned & (r != ctl.CANCEL)
        robot_takes = r_active & (r_need <= d_h)
        rules = scenario.human_config.rules  # its sampler-only rules are off without mc_sampler (Rules checks)
        if rules.takeover_ends_on_human_success:
            # the human's MDP reached GlobalSuccess during the take-over: the robot's storing ends the package now
            ends = r_active & ~robot_takes & (h == _GA) & (hs.s == _SUCCESS)
            robot_takes = robot_takes | ends
            r_need = jnp.where(ends, d_h, r_need)
        r_next = jnp.where(r_active & ~robot_takes, r_need - d_h, 0.0)
        holds = (carrying | ((h == _GA) & (hs.s == _SUCCESS) & ~r_active))
        finishes = d_need <= timeout
        human_places = holds & finishes
        carry_next = jnp.where(holds & ~finishes, d_need - timeout, 0.0)
        dur = jnp.where(robot_takes, r_need, d_h) + envp.decision_latency
        ok = jax.random.uniform(k_place) < jnp.where(robot_takes, ev.robot_accuracy, ctx["p_correct"])
        if scenario.task_config.n_trays == 1:  # one tray (the simulation study's storage): no wrong tray
            ok = jnp.bool_(True)
        placed = robot_takes | human_places
        elapsed = env["wait"] + dur
        held = holds | r_active  # a held cube is neither lost to the belt nor given up
        lost = ~placed & ~held & (elapsed > ev.wait_time)
        # giving up fails the subtask only where the task rules say so; else the cube waits on the belt
        human_fail = (hs.s == _FAIL) & ~placed & ~held & scenario.task_config.give_up_fails
        sub_success = placed & ok
        sub_fail = (placed & ~ok) | lost | human_fail
        end = sub_success | sub_fail
        # sensing (fabric_jax.sim.event.true_observables, sensed_grasp_failed): with the original's sampler a
        # walked-away human stays out of range while it idles, and its sensing rules (Rules.sense_*) apply
        true5, away = event_true_observables(h, hs.s, env["away"], rules.mc_sampler, rules, env["prev_h"],
                                             end & ~human_places)
        obs5 = sense_flip(k_conf, true5, envp.p_miss, envp.p_false)
        placed_by = jnp.where(robot_takes, 2, jnp.where(human_places, 1, 0)).astype(jnp.int32)
        grasp_failed = sensed_grasp_failed(h, hs.s, rules, env["prev_h"], env["prev_failed"])
        zero = jnp.float32(0.0)
        return Resolution(env=dict(wait=jnp.where(end, zero, elapsed), carry=jnp.where(end, zero, carry_next),
                                   rcarry=jnp.where(end, zero, r_next), away=away & ~end,
                                   prev_h=jnp.where(end, -1, h).astype(jnp.int32), prev_failed=grasp_failed & ~end),
                          duration=dur, obs5=obs5,
                          sub_success=sub_success, sub_fail=sub_fail, placed_by=placed_by, placed_ok=ok,
                          action_duration=jnp.where((d_raw < timeout) & ~carrying & ~gave_up, d_raw, 0.0),
                          grasp_failed=grasp_failed, true5=true5)


def get_backend(name: str):
    """The backend object for ``Scenario.backend`` (the MJX one is imported on first use)."""
    if name == "event":
        return EventBackend
    if name == "mjx":
        from fabric_jax.sim.mjx_backend import MjxBackend

        return MjxBackend
    raise ScenarioError(f"Scenario: field 'backend': unknown {name!r} (expected 'event' or 'mjx')")


def _task(key, rp: ctl.RobotPolicy, traits, hs0: HumanState, bparams, scenario: Scenario, task_index):
    """One task for one pair. Returns (human history after the task, step log, task log).

    The decision-step logic (robot, human, rewards, belief, counters) is shared; the backend
    (``scenario.backend``) resolves what happens physically during the step.
    """
    backend = get_backend(scenario.backend)
    cfg = scenario.task_config
    envp = bparams if isinstance(bparams, EnvParams) else bparams["env"]
    hp = make_params(traits, hs0, scenario.human_config)
    expertise, fatigue = task_traits(hp)
    ctx = backend.task_context(bparams, scenario, expertise, fatigue)
    apomdp_states = rp.model.states if rp.model.states else hspec.APOMDP_STATES

    rs0 = ctl.robot_reset(rp)
    init = _Step(hs=start_task(hs0, scenario.human_config), rs=rs0,
                 env=backend.init(key, ctx, scenario, task_index), subtask=jnp.int32(0), n_succ=jnp.int32(0),
                 n_fail=jnp.int32(0), h_attempts=jnp.int32(0), h_succ=jnp.int32(0), warnings=jnp.int32(0),
                 t_total=jnp.float32(0), utility=jnp.float32(0), disc=jnp.float32(1),
                 done=jnp.bool_(False), last_warn=jnp.bool_(False), last_detected=jnp.bool_(True),
                 est_hits=jnp.int32(0), n_steps=jnp.int32(0))

    def step(c: _Step, k):
        k_h, k_d, k_r, k_place, k_conf = jax.random.split(k, 5)
        live = ~c.done
        r = ctl.robot_act(rp, c.rs, c.last_warn, c.last_detected)
        hs, h = human_step(k_h, hp, c.hs, r, envp.robot_effect_prob, envp.plan_answer)
        # a human busy placing the cube (carrying it) goes on with the grasp; its MDP waits
        busy = backend.human_busy(c.env)
        hs = jax.tree_util.tree_map(lambda a, b: jnp.where(busy, a, b), c.hs, hs)
        h = jnp.where(busy, jnp.int32(_GA), h).astype(jnp.int32)
        warned = h == _WARN
        res = backend.resolve((k_d, k_r, k_place, k_conf), ctx, c.env, r, h, c.hs, hs, scenario, live)
        dur = res.duration
        sub_success, sub_fail = res.sub_success, res.sub_fail
        placed = res.placed_by > 0
        human_places = res.placed_by == 1
        ok = res.placed_ok
        sub_end = sub_success | sub_fail
        n_succ = c.n_succ + sub_success
        n_fail = c.n_fail + sub_fail
        subtask = c.subtask + sub_end
        task_success = sub_end & (n_succ >= cfg.global_success)
        task_fail = sub_end & ~task_success & ((n_fail >= cfg.global_fail) | (subtask >= cfg.n_subtasks))
        obs = jnp.concatenate([res.obs5, jnp.stack([task_success, task_fail, sub_success, sub_fail])])
        code9 = obsmod.encode(obs)
        cls = obsmod.code_to_class(code9, scenario.obs_model)
        rec = obs  # what the 6-bit ABPS code records (Resolution.true5)
        if scenario.setting == "simulation_study" and res.true5 is not None:
            rec = jnp.concatenate([jnp.asarray(res.true5, bool), obs[5:]])
        code6 = (obsmod.abps_code6(rec) if res.grasp_failed is None
                 else obsmod.abps_code6_sensed(rec, res.grasp_failed))
        reward = TEAM_SUCCESS * sub_success + TEAM_FAIL * sub_fail + TEAM_WARNING * warned
        # robot belief; a new cube resets it to b0
        rs = ctl.robot_observe(rp, c.rs, r, cls, dur, placed, sub_fail, obs5=obs[:5])
        fresh = rs0.replace(last_failed=jnp.asarray(sub_fail), recovered=rs.recovered)
        rs = jax.tree_util.tree_map(lambda a, b: jnp.where(sub_end, a, b), fresh, rs)
        truth = ground_truth(hs, apomdp_states)
        hit = jnp.argmax(rs.belief) == truth
        # the human starts the next cube fresh
        hs_next = hs.replace(s=jnp.where(sub_end, jnp.int32(_TASKHUMAN), hs.s),
                             n_fail=jnp.where(sub_end, 0, hs.n_fail))
        new = _Step(hs=hs_next, rs=rs, env=res.env, subtask=subtask, n_succ=n_succ, n_fail=n_fail,
                    h_attempts=c.h_attempts + human_places + (h == _GA) * (hs.s == _FAIL),
                    h_succ=c.h_succ + (human_places & ok), warnings=c.warnings + warned,
                    t_total=c.t_total + dur,
                    utility=c.utility + c.disc * reward, disc=c.disc * envp.gamma,
                    done=task_success | task_fail, last_warn=obs[3], last_detected=obs[0],
                    est_hits=c.est_hits + hit, n_steps=c.n_steps + 1)
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(live, a, b), new, c)
        log = StepLog(valid=live, obs=obs, code9=code9, code6=code6, obs_class=cls, robot_action=r,
                      human_action=h, human_state=hs.s, true_state=truth, belief=rs.belief,
                      reward=jnp.where(live, reward, 0.0), duration=dur, subtask=c.subtask,
                      placed_by=jnp.where(live, res.placed_by, 0), placed_ok=live & placed & ok,
                      action_duration=jnp.where(live, res.action_duration, 0.0), poses=res.poses)
        return new, log

    final, steps = jax.lax.scan(step, init, jax.random.split(key, scenario.max_steps))
    n_sub = jnp.maximum(final.subtask, 1)
    succ_rate = final.n_succ / n_sub
    contrib = final.h_succ / jnp.maximum(final.n_succ, 1)
    tl = TaskLog(
        utility=final.utility, task_success=final.n_succ >= cfg.global_success, success_rate=succ_rate,
        human_success_rate=final.h_succ / jnp.maximum(final.h_attempts, 1), human_contribution=contrib,
        efficiency=succ_rate * contrib, warnings=final.warnings, duration=final.t_total, n_steps=final.n_steps,
        n_subtasks=final.subtask, estimation_accuracy=final.est_hits / jnp.maximum(final.n_steps, 1),
        truncated=~final.done, recovered=final.rs.recovered, policy_id=jnp.int32(-1), type_id=jnp.int32(-1),
        expertise=expertise.astype(jnp.float32), fatigue=fatigue.astype(jnp.float32))
    hist = next_task(final.hs.replace(interfered=final.hs.interfered))
    return hist, steps, tl


def task_traits(hp):
    """(expertise, fatigue) in [0, 1] of a type in the current task, from ``HumanParams``.

    A trait type (or a ``TableType`` given traits) uses its effective traits (fatigue = 1 -
    effective stamina); a ``TableType`` without traits counts as average (expertise 0.5, no
    fatigue).
    """
    has_traits = hp.traits[0] >= 0
    expertise = jnp.clip(jnp.where(has_traits, hp.eff_traits[0], 0.5), 0.0, 1.0)
    fatigue = jnp.where(has_traits, jnp.clip(1.0 - hp.eff_traits[1], 0.0, 1.0), 0.0)
    return expertise, fatigue


def run_task(key, rp: ctl.RobotPolicy, human, human_history: HumanState, event_params, scenario: Scenario,
             task_index):
    """One task of one (robot policy, human) pair: the public form of the per-task step scan.

    rp: one (unstacked) ``RobotPolicy``; human: traits (4,) or one ``TableType``;
    human_history: the human's ``HumanState`` at the task start (``initial_state()`` for a new
    person); task_index: index into ``scenario.task_config`` (may be traced); event_params: the
    world's parameters: ``EnvParams`` (or an ``EventParams`` / None: the scenario's defaults
    around it), or what ``backend_params`` returned.
    Returns (history after the task, StepLog (max_steps, ...), TaskLog of scalars). Jittable.
    """
    if not (isinstance(event_params, dict) and "env" in event_params):
        event_params = backend_params(scenario, event_params)
    return _task(key, rp, human, human_history, event_params, scenario, task_index)


def n_humans(humans) -> int:
    """Number of humans in a batch: traits (n, 4) or a ``TableType`` with a leading axis."""
    return int(np.shape(humans.T)[0]) if isinstance(humans, TableType) else int(np.shape(humans)[0])


def index_humans(humans, i):
    """Human ``i`` of a batch (traits row or ``TableType`` slice); ``i`` may be traced."""
    if isinstance(humans, TableType):
        return jax.tree_util.tree_map(lambda x: x[i], humans)
    return humans[i]


def _pair(key, rp, traits, ev, scenario: Scenario):
    """All tasks of one pair: scan over tasks carrying the human's history."""
    hs = initial_state()
    task_ids = jnp.asarray(scenario.task_ids, jnp.int32)

    def body(hs, x):
        k, i = x
        hs, steps, tl = _task(k, rp, traits, hs, ev, scenario, task_ids[i % task_ids.shape[0]])
        if not scenario.log_steps:
            steps = StepLog(valid=steps.valid, obs=None, code9=steps.code9, code6=steps.code6,
                            obs_class=steps.obs_class, robot_action=steps.robot_action, human_action=None,
                            human_state=None,
                            true_state=None, belief=None, reward=None, duration=None, subtask=None,
                            placed_by=None, placed_ok=None, action_duration=None, poses=None)
        return hs, (steps, tl)

    keys = jax.random.split(key, scenario.n_tasks)
    _, (steps, tasks) = jax.lax.scan(body, hs, (keys, jnp.arange(scenario.n_tasks)))
    return steps, tasks


def pair_grid(n_policies: int, n_types: int, n_seeds: int = 1):
    """(policy_id, type_id, seed) index arrays of the full grid, each (n_policies*n_types*n_seeds,)."""
    p, t, s = np.meshgrid(np.arange(n_policies), np.arange(n_types), np.arange(n_seeds), indexing="ij")
    return p.ravel().astype(np.int32), t.ravel().astype(np.int32), s.ravel().astype(np.int32)


def check_batch(robot_policies, traits, policy_ids, type_ids) -> None:
    """Host-side checks of a pair batch (shapes, id ranges); raises ``ScenarioError``."""
    n_pol = int(np.shape(robot_policies.kind)[0])
    n_typ = n_humans(traits)
    if not isinstance(traits, TableType) and np.shape(traits)[-1] != len(hspec.TRAITS):
        raise ScenarioError(f"rollout: human traits of shape {np.shape(traits)} (expected (n_types, 4))")
    if np.shape(policy_ids) != np.shape(type_ids):
        raise ScenarioError(f"rollout: policy_ids {np.shape(policy_ids)} and type_ids {np.shape(type_ids)} differ in shape")
    pid, tid = np.asarray(policy_ids), np.asarray(type_ids)
    if pid.size and (pid.min() < 0 or pid.max() >= n_pol):
        raise ScenarioError(f"rollout: policy_ids out of range 0..{n_pol - 1} (got {pid.min()}..{pid.max()})")
    if tid.size and (tid.min() < 0 or tid.max() >= n_typ):
        raise ScenarioError(f"rollout: type_ids out of range 0..{n_typ - 1} (got {tid.min()}..{tid.max()})")


def rollout_pairs(key, robot_policies: ctl.RobotPolicy, traits, policy_ids, type_ids, scenario: Scenario,
                  event_params: EventParams | EnvParams | None = None, env_params: EnvParams | None = None):
    """Roll out the pairs (robot_policies[policy_ids[i]], traits[type_ids[i]]), one key each.

    robot_policies: a stacked ``RobotPolicy`` (leading axis n_policies); traits: (n_types, 4), or a
    ``TableType`` with a leading axis n_types (reference human MDPs as types).
    env_params: the world (``EnvParams``; default ``default_env_params(scenario)``);
    event_params: the older form (an ``EventParams`` inside the defaults), used when env_params is None.
    Returns (StepLog, TaskLog) with leading axes (n_pairs, n_tasks[, max_steps]).
    """
    check_batch(robot_policies, traits, policy_ids, type_ids)
    bparams = backend_params(scenario, env_params if env_params is not None else event_params)
    keys = jax.random.split(key, int(np.shape(policy_ids)[0]))
    humans = traits if isinstance(traits, TableType) else jnp.asarray(traits, jnp.float32)
    return _rollout_jit(keys, robot_policies, humans, jnp.asarray(policy_ids),
                        jnp.asarray(type_ids), bparams, scenario)


def backend_params(scenario: Scenario, params: EnvParams | EventParams | None = None):
    """The traced parameters of ``scenario.backend``: the ``EnvParams`` (event; ``as_env_params``)
    or a dict of the loaded scene and the ``EnvParams`` (mjx)."""
    env = as_env_params(scenario, params)
    if scenario.backend == "mjx":
        from fabric_jax.sim import mjx_backend

        return mjx_backend.backend_params(scenario, env)
    return env


def rollout_traced(keys, robot_policies, traits, policy_ids, type_ids, ev, scenario: Scenario):
    """The un-jitted body of ``rollout_pairs`` for callers that jit/vmap it themselves (e.g. over a
    batch of ``EnvParams``): keys (n_pairs,), ids (n_pairs,) int32 arrays, ev from
    ``backend_params`` (or its traced equivalent). Returns (StepLog, TaskLog)."""
    def one(k, p, t):
        rp = jax.tree_util.tree_map(lambda x: x[p], robot_policies)
        steps, tasks = _pair(k, rp, index_humans(traits, t), ev, scenario)
        n = scenario.n_tasks
        tasks = tasks._replace(policy_id=jnp.full((n,), p, jnp.int32), type_id=jnp.full((n,), t, jnp.int32))
        return steps, tasks

    return jax.vmap(one)(keys, policy_ids, type_ids)


_rollout_jit = jitcache.jit(rollout_traced, static_argnames=("scenario",))  # traced programs cached on disk


def rollout(key, robot_policies: ctl.RobotPolicy, human_traits, scenario: Scenario, n_seeds: int = 1,
            event_params: EventParams | EnvParams | None = None, env_params: EnvParams | None = None,
            side_by_side: bool = False):
    """Every (policy, type, seed) of the grid. Returns (StepLog, TaskLog, (policy_ids, type_ids, seeds)).

    side_by_side: every task of every pair at once (``mjx_backend.rollout_pairs_parallel``, rounds to the
    fixed point of the humans' histories): the same logs as numpy arrays, a few tasks' depth instead of
    ``n_tasks``' (one round where no robot can interfere)."""
    n_pol = int(np.shape(robot_policies.kind)[0])
    pid, tid, seed = pair_grid(n_pol, n_humans(human_traits), n_seeds)
    if side_by_side:
        from fabric_jax.sim.mjx_backend import rollout_pairs_parallel

        world = env_params if env_params is not None else event_params
        steps, tasks, _ = rollout_pairs_parallel(key, robot_policies, human_traits, pid, tid, scenario, world,
                                                 count=False)
        return steps, tasks, (pid, tid, seed)
    steps, tasks = rollout_pairs(key, robot_policies, human_traits, pid, tid, scenario, event_params, env_params)
    return steps, tasks, (pid, tid, seed)
