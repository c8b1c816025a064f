"""Acting: controllers that turn human and robot actions into physics, and the
subtask/task logic of the conveyor (pure functions over pytrees, MJX inside).

``env_reset(key, params, task_id) -> PhysState`` puts the first cube of task
``task_id`` at the belt's start. ``env_step(key, params, actors, state,
human_action, robot_action) -> (state, Events)`` advances one control tick
(``params.cfg.n_substeps`` MJX steps). An action value in ``[0, A)`` (re)starts
that action this tick; ``NO_CHANGE`` (-1) lets the running one go on.

Human actions (``scene.HUMAN_ACTIONS``): graspAttempt 0, lookAround 1, idle 2,
walkAway 3, warnRobot 4. Robot actions (``scene.ROBOT_ACTIONS``, A-POMDP
order): idle 0, grasp 1, cancel 2, point 3, graspPlanning 4.

Controllers (kinematic, mocap): every target is approached in a straight line
at the actor's speed, so each action's duration is distance / speed:

- graspAttempt / grasp: reach the cube (tracking it, clipped to the pick zone;
  the grasp needs the cube free, on the belt, inside the pick zone), attempt
  the grasp (success with ``p_grasp``), carry the cube to the drop point above
  a tray (the rule's tray with ``p_correct``, else one of the others,
  uniformly), release it (it falls and lands under MJX physics), go back to
  rest / home. *Done* at release, or when the attempt fails (failed grasp,
  the other actor took the cube, the subtask ended).
- lookAround: the head turns to ``look_yaw`` and back at ``yaw_speed``; done
  when back. idle: the hand rests; done after ``idle_hold`` s at rest.
  walkAway: hand and head move ``away_offset_y`` at ``walk_speed``; done on
  arrival. warnRobot: the hand rises to the warning pose; done after
  ``warn_hold`` s there.
- robot idle: home. cancel: release anything held where it is, go home.
  point: hover above the cube. graspPlanning: halfway from home toward the
  pre-grasp hover (the planning gesture). Done on arrival.

Subtask outcomes come from the physical state: a free cube resting inside a
tray's footprint is a tray update (success when it is the rule's tray); a
cube run past the belt's end is in the uninspected bin, and a cube resting on
the table outside the trays and the belt was dropped; both are subtask fails.
The belt stops when the cube reaches the stop sensor, waits ``PhysState.wait_limit``
(the scene's ``wait_time`` unless a rollout's ``EnvParams`` set it), then runs on. The task ends at ``global_success`` successes, ``global_fail`` fails
or after ``n_subtasks`` cubes; afterwards the state is frozen.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import struct
from fabric_jax.sim.scene import HUMAN_ACTIONS, ROBOT_ACTIONS, SceneParams

__all__ = [
    "ActorParams",
    "ActorParamsError",
    "PhysState",
    "Events",
    "NO_CHANGE",
    "H_GRASP", "H_LOOK", "H_IDLE", "H_WALK", "H_WARN",
    "R_IDLE", "R_GRASP", "R_CANCEL", "R_POINT", "R_PLAN",
    "HOLDER_NONE", "HOLDER_HUMAN", "HOLDER_ROBOT",
    "actor_params",
    "actor_params_from_traits",
    "actor_params_traced",
    "check_actor_params",
    "env_reset",
    "env_step",
    "contact_count",
]

NO_CHANGE = -1
H_GRASP, H_LOOK, H_IDLE, H_WALK, H_WARN = range(5)
R_IDLE, R_GRASP, R_CANCEL, R_POINT, R_PLAN = range(5)
HOLDER_NONE, HOLDER_HUMAN, HOLDER_ROBOT = 0, 1, 2
assert HUMAN_ACTIONS[H_GRASP] == "graspAttempt" and HUMAN_ACTIONS[H_WARN] == "warnRobot"
assert ROBOT_ACTIONS[R_GRASP] == "grasp" and ROBOT_ACTIONS[R_PLAN] == "graspPlanning"

# controller phases
_P_POSE, _P_REACH, _P_CARRY, _P_BACK = 0, 1, 2, 3


class ActorParamsError(ValueError):
    """Actor parameters out of range; the message names the field."""


@struct.dataclass
class ActorParams:
    """Per-pair bodies and skills (float32 scalars, or ``(B,)`` for a batch).

    Speeds in m/s (``*_yaw_speed`` in rad/s), holds in s, probabilities in [0, 1].
    ``human_p_grasp``: a grasp attempt picks the cube up; ``human_p_correct``:
    the cube goes to the rule's tray (both follow expertise and fatigue, see
    ``actor_params_from_traits``). The robot's ``robot_p_correct`` >= 0.95.
    """

    human_hand_speed: jax.Array  # () or (B,) float32, m/s
    human_walk_speed: jax.Array  # () or (B,) float32, m/s
    human_yaw_speed: jax.Array   # () or (B,) float32, rad/s
    human_p_grasp: jax.Array     # () or (B,) float32, probability in [0, 1]
    human_p_correct: jax.Array   # () or (B,) float32, probability in [0, 1]
    human_idle_hold: jax.Array   # () or (B,) float32, s
    human_warn_hold: jax.Array   # () or (B,) float32, s
    robot_speed: jax.Array       # () or (B,) float32, m/s
    robot_p_grasp: jax.Array     # () or (B,) float32, probability in [0, 1]
    robot_p_correct: jax.Array   # () or (B,) float32, probability in [0.95, 1]


_ACTOR_DEFAULTS = dict(
    human_hand_speed=0.5, human_walk_speed=1.0, human_yaw_speed=2.0, human_p_grasp=0.9,
    human_p_correct=0.9, human_idle_hold=1.0, human_warn_hold=0.5, robot_speed=0.35,
    robot_p_grasp=0.99, robot_p_correct=0.97,
)


def actor_params(**overrides: Any) -> ActorParams:
    """ActorParams with defaults (see ``_ACTOR_DEFAULTS``), validated."""
    unknown = set(overrides) - set(_ACTOR_DEFAULTS)
    if unknown:
        raise ActorParamsError(f"ActorParams: unknown field(s) {sorted(unknown)}")
    vals = {**_ACTOR_DEFAULTS, **overrides}
    arrays = {k: jnp.asarray(np.asarray(v, np.float32)) for k, v in vals.items()}
    shapes = {k: a.shape for k, a in arrays.items() if a.shape != ()}
    if len(set(shapes.values())) > 1:
        raise ActorParamsError(f"ActorParams: batch shapes do not match: {shapes}")
    if shapes:
        shape = next(iter(shapes.values()))
        arrays = {k: jnp.broadcast_to(a, shape) for k, a in arrays.items()}
    p = ActorParams(**arrays)
    check_actor_params(p)
    return p


def check_actor_params(p: ActorParams) -> None:
    """Host-side range check; raises ``ActorParamsError`` naming the field."""
    shapes = {f.name: np.shape(getattr(p, f.name)) for f in dataclasses.fields(p)}
    if len(set(shapes.values())) > 1:
        raise ActorParamsError(f"ActorParams: batch shapes do not match: {shapes}")
    for f in dataclasses.fields(p):
        v = np.asarray(getattr(p, f.name), np.float64)
        if not np.all(np.isfinite(v)):
            raise ActorParamsError(f"ActorParams: field '{f.name}': non-finite value")
        if f.name.startswith(("human_p_", "robot_p_")):
            if np.any((v < 0) | (v > 1)):
                raise ActorParamsError(f"ActorParams: field '{f.name}': probability outside [0, 1]: {v.min()}..{v.max()}")
        elif f.name.endswith("_hold"):
            if np.any(v < 0):
                raise ActorParamsError(f"ActorParams: field '{f.name}': negative time {v.min()}")
        elif np.any(v <= 0):
            raise ActorParamsError(f"ActorParams: field '{f.name}': speed must be > 0, got {v.min()}")


def actor_params_from_traits(expertise, stamina, fatigue=0.0, **robot_overrides: Any) -> ActorParams:
    """Default mapping from human traits to bodies and skills (all in [0, 1]).

    Expertise raises hand speed (0.3 .. 0.7 m/s), grasp success (0.75 .. 0.98)
    and tray correctness (0.70 .. 0.98); fatigue (e.g. grown with tasks
    handled, weighed by ``1 - stamina``) scales speed by ``1 - 0.4 f`` and
    lowers both probabilities by up to 0.15. Arrays broadcast to one batch.
    """
    e, s, f = (np.asarray(x, np.float64) for x in (expertise, stamina, fatigue))
    for name, v in (("expertise", e), ("stamina", s), ("fatigue", f)):
        if np.any(~np.isfinite(v)) or np.any((v < 0) | (v > 1)):
            raise ActorParamsError(f"actor_params_from_traits: '{name}' outside [0, 1]")
    e, s, f = np.broadcast_arrays(e, s, f)
    skills = _trait_skills(e, s, f, np)
    return actor_params(
        **skills,
        **{k: np.full(e.shape, v) for k, v in {
            "robot_speed": _ACTOR_DEFAULTS["robot_speed"],
            "robot_p_grasp": _ACTOR_DEFAULTS["robot_p_grasp"],
            "robot_p_correct": _ACTOR_DEFAULTS["robot_p_correct"], **robot_overrides}.items()},
    )


def _trait_skills(e, s, f, xp):
    """The human fields of ``actor_params_from_traits`` (``xp``: numpy or jax.numpy)."""
    eff = f * (1.0 - 0.5 * s)
    one = xp.ones_like(e)
    return dict(
        human_hand_speed=(0.3 + 0.4 * e) * (1.0 - 0.4 * eff),
        human_walk_speed=one * (1.0 - 0.3 * eff),
        human_yaw_speed=one * 2.0,
        human_p_grasp=xp.clip(0.75 + 0.23 * e - 0.15 * eff, 0.0, 1.0),
        human_p_correct=xp.clip(0.70 + 0.28 * e - 0.15 * eff, 0.0, 1.0),
        human_idle_hold=one * 1.0,
        human_warn_hold=one * 0.5,
    )


def actor_params_traced(expertise, stamina, fatigue) -> ActorParams:
    """``actor_params_from_traits`` for traced values inside jit (no host-side checks; the inputs
    are clipped to [0, 1]); the robot keeps the defaults."""
    e, s, f = (jnp.clip(jnp.asarray(x, jnp.float32), 0.0, 1.0) for x in (expertise, stamina, fatigue))
    e, s, f = jnp.broadcast_arrays(e, s, f)
    skills = _trait_skills(e, s, f, jnp)
    robot = {k: jnp.full(e.shape, _ACTOR_DEFAULTS[k], jnp.float32)
             for k in ("robot_speed", "robot_p_grasp", "robot_p_correct")}
    return ActorParams(**{k: jnp.asarray(v, jnp.float32) for k, v in skills.items()}, **robot)


@struct.dataclass
class Events:
    """What happened during one tick (booleans / int32 scalars).

    ``outcome_tray``: tray the cube landed in (-1: bin or dropped, or no
    outcome); ``placed_by``: HOLDER_* of the last holder of a landed cube.
    """

    subtask_success: jax.Array     # () bool
    subtask_fail: jax.Array        # () bool
    tray_update: jax.Array         # () bool: a cube landed in a tray (right or wrong)
    to_bin: jax.Array              # () bool: ran off the belt into the uninspected bin
    dropped: jax.Array             # () bool: landed on the table outside trays and belt
    outcome_tray: jax.Array        # () int32: tray index, -1 for none
    placed_by: jax.Array           # () int32: HOLDER_*
    task_success: jax.Array        # () bool
    task_fail: jax.Array           # () bool
    human_done: jax.Array          # () bool: the human's action finished
    robot_done: jax.Array          # () bool: the robot's action finished
    human_grasped: jax.Array       # () bool
    human_grasp_failed: jax.Array  # () bool
    robot_grasped: jax.Array       # () bool
    robot_grasp_failed: jax.Array  # () bool
    robot_interfered: jax.Array    # () bool: the robot took the cube while the human reached for it
    cube_arrived: jax.Array        # () bool: the belt stopped at the stop sensor


@struct.dataclass
class PhysState:
    """Physical + logical state of one pair (add a leading axis for a batch).

    ``data``: mjx.Data (cube qpos/qvel); ``mocap_pos`` / ``mocap_quat``: 0 hand, 1 head, 2 effector.
    Times in s. Counters are int32. ``events``: the last tick's Events.
    """

    data: Any                  # mjx.Data of ``scene.physics_mjcf``: qpos (3,) / qvel (3,) cube
    mocap_pos: jax.Array       # (3, 3) float32, m: hand, head, effector (kinematic bodies)
    mocap_quat: jax.Array      # (3, 4) float32: their orientations (wxyz; the head's yaw)
    t: jax.Array               # () float32, s since reset
    task_id: jax.Array         # () int32: row of the task config's rules
    subtask: jax.Array         # () int32: index of the current cube
    colour: jax.Array          # () int32: the current cube's colour
    correct_tray: jax.Array    # () int32: the rule's tray for it
    belt_on: jax.Array         # () bool
    waited: jax.Array          # () bool: the belt already stopped for this cube
    wait_timer: jax.Array      # () float32, s stopped at the sensor
    holder: jax.Array          # () int32: HOLDER_* holding the cube now
    last_holder: jax.Array     # () int32: HOLDER_* that held it last
    target_tray: jax.Array     # () int32: tray the carrier heads for, -1 for none
    hand_vel: jax.Array        # (3,) float32, m/s
    ee_vel: jax.Array          # (3,) float32, m/s
    head_yaw: jax.Array        # () float32, rad
    head_yaw_rate: jax.Array   # () float32, rad/s
    h_action: jax.Array        # () int32: running human action (H_*)
    h_phase: jax.Array         # () int32: its controller phase
    h_timer: jax.Array         # () float32, s since the action started
    h_hold: jax.Array          # () float32, s spent at the action's pose
    h_done: jax.Array          # () bool
    r_action: jax.Array        # () int32: running robot action (R_*)
    r_phase: jax.Array         # () int32: its controller phase
    r_timer: jax.Array         # () float32, s since the action started
    r_done: jax.Array          # () bool
    n_success: jax.Array       # () int32: subtask successes
    n_fail: jax.Array          # () int32: subtask fails
    n_success_human: jax.Array  # () int32: successes placed by the human
    n_success_robot: jax.Array  # () int32: successes placed by the robot
    tray_load: jax.Array       # (n_trays,) int32: cubes landed per tray
    bin_load: jax.Array        # () int32: cubes in the uninspected bin
    done: jax.Array            # () bool: task over (state frozen)
    task_success: jax.Array    # () bool
    events: Events             # the last tick's events
    wait_limit: jax.Array = None  # () float32, s the belt stops at the sensor (``env_reset``: the scene's wait_time)


def contact_count(data) -> int:
    """Static number of contacts MJX evaluates per step (``ncon``)."""
    impl = getattr(data, "_impl", None)
    if impl is not None and hasattr(impl, "ncon"):
        return int(impl.ncon)
    return int(data.ncon)


def _no_events(n_trays: int) -> Events:
    f = jnp.asarray(False)
    return Events(
        subtask_success=f, subtask_fail=f, tray_update=f, to_bin=f, dropped=f,
        outcome_tray=jnp.asarray(-1, jnp.int32), placed_by=jnp.asarray(0, jnp.int32),
        task_success=f, task_fail=f, human_done=f, robot_done=f, human_grasped=f,
        human_grasp_failed=f, robot_grasped=f, robot_grasp_failed=f, robot_interfered=f,
        cube_arrived=f,
    )


def _yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def env_reset(key: jax.Array, params: SceneParams, task_id=0) -> PhysState:
    """Start task ``task_id`` (0-based index into ``params.task``'s rules).

    ``key`` is accepted for API symmetry (the reset is deterministic).
    Returns a ``PhysState``; vmap over ``task_id`` (or keys) for a batch.
    """
    del key
    from mujoco import mjx

    cfg = params.cfg
    m = params.model
    d = mjx.make_data(m, impl="jax")
    task_id = jnp.asarray(task_id, jnp.int32)
    colour = params.colour_order[0]
    d = d.replace(qpos=jnp.asarray(cfg.cube_start, jnp.float32), qvel=jnp.zeros(3, jnp.float32))
    i32 = lambda v: jnp.asarray(v, jnp.int32)
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    b = lambda v: jnp.asarray(v, bool)
    return PhysState(
        data=d, mocap_pos=jnp.asarray([cfg.hand_rest, cfg.head_pos, cfg.ee_home], jnp.float32),
        mocap_quat=jnp.asarray([[1.0, 0, 0, 0]] * 3, jnp.float32),
        t=f32(0.0), task_id=task_id, subtask=i32(0), colour=colour,
        correct_tray=params.rules[task_id, 0, colour],
        belt_on=b(True), waited=b(False), wait_timer=f32(0.0),
        holder=i32(HOLDER_NONE), last_holder=i32(HOLDER_NONE), target_tray=i32(-1),
        hand_vel=jnp.zeros(3, jnp.float32), ee_vel=jnp.zeros(3, jnp.float32),
        head_yaw=f32(0.0), head_yaw_rate=f32(0.0),
        h_action=i32(H_IDLE), h_phase=i32(_P_POSE), h_timer=f32(0.0), h_hold=f32(0.0), h_done=b(False),
        r_action=i32(R_IDLE), r_phase=i32(_P_POSE), r_timer=f32(0.0), r_done=b(False),
        n_success=i32(0), n_fail=i32(0), n_success_human=i32(0), n_success_robot=i32(0),
        tray_load=jnp.zeros(cfg.n_trays, jnp.int32), bin_load=i32(0),
        done=b(False), task_success=b(False), events=_no_events(cfg.n_trays), wait_limit=f32(cfg.wait_time),
    )


def _move(pos, target, speed, dt):
    """Straight-line move toward ``target`` by at most ``speed * dt``."""
    step = target - pos
    dist = jnp.sqrt(jnp.sum(step * step))
    max_step = speed * dt
    frac = jnp.where(dist > max_step, max_step / jnp.maximum(dist, 1e-9), 1.0)
    return pos + step * frac


def _near(a, b, tol):
    return jnp.sum((a - b) ** 2) <= tol * tol


def _choose_tray(u, correct, p_correct, n_trays):
    """Rule's tray with prob ``p_correct``, else one of the others uniformly."""
    if n_trays == 1:
        return correct
    ok = u < p_correct
    v = jnp.clip((u - p_correct) / jnp.maximum(1.0 - p_correct, 1e-6), 0.0, 0.999999)
    other = (correct + 1 + jnp.floor(v * (n_trays - 1)).astype(jnp.int32)) % n_trays
    return jnp.where(ok, correct, other)


def _start(action, phase, timer, hold, done, cmd, grasp_code):
    new = cmd >= 0
    action = jnp.where(new, cmd, action)
    phase = jnp.where(new, jnp.where(cmd == grasp_code, _P_REACH, _P_POSE), phase)
    if grasp_code == H_GRASP:  # human lookAround uses phase 1 = turning out
        phase = jnp.where(new & (cmd == H_LOOK), _P_REACH, phase)
    timer = jnp.where(new, 0.0, timer)
    hold = jnp.where(new, 0.0, hold) if hold is not None else None
    done = jnp.where(new, False, done)
    return action, phase, timer, hold, done


def _substep(params: SceneParams, actors: ActorParams, rnd, s: PhysState, ev: Events):
    """One physics step: controllers, grasp/release, belt, MJX step, outcomes."""
    from mujoco import mjx

    cfg, task = params.cfg, params.task
    dt = cfg.timestep
    h = cfg.cube_half
    n_trays = cfg.n_trays
    d = s.data
    cube = d.qpos
    hand, head, ee = s.mocap_pos[0], s.mocap_pos[1], s.mocap_pos[2]
    tray_x = jnp.asarray(cfg.tray_x, jnp.float32)

    # --- where things are ----------------------------------------------------
    free = s.holder == HOLDER_NONE
    at_table = cube[2] < h + 0.004
    on_belt_xy = (cube[0] >= cfg.belt_start - h) & (cube[0] <= cfg.belt_end) & (
        jnp.abs(cube[1]) <= cfg.belt_half_width)
    in_pick = on_belt_xy & (jnp.abs(cube[0] - cfg.stop_x) <= cfg.pick_half_length) & at_table
    graspable = free & in_pick & ~s.done
    grip = cube + jnp.asarray([0.0, 0.0, h], jnp.float32)  # top face of the cube
    pick_pt = jnp.stack([jnp.clip(cube[0], cfg.stop_x - cfg.pick_half_length,
                                  cfg.stop_x + cfg.pick_half_length), 0.0 * cube[1], jnp.asarray(2 * h)])
    reach_pt = jnp.where(free & on_belt_xy, jnp.where(in_pick, grip, pick_pt), pick_pt)
    drop_z = cfg.carry_height + 2 * h

    def drop_pt(tray):
        return jnp.stack([tray_x[jnp.clip(tray, 0, n_trays - 1)], jnp.asarray(cfg.tray_y), jnp.asarray(drop_z)])

    hand_rest = jnp.asarray(cfg.hand_rest, jnp.float32)
    hand_warn = jnp.asarray(cfg.hand_warn, jnp.float32)
    hand_away = jnp.asarray(cfg.hand_away, jnp.float32)
    head_home = jnp.asarray(cfg.head_pos, jnp.float32)
    head_away = jnp.asarray(cfg.head_away, jnp.float32)
    ee_home = jnp.asarray(cfg.ee_home, jnp.float32)
    hover = jnp.stack([reach_pt[0], reach_pt[1], jnp.asarray(cfg.hover_height + 2 * h)])
    plan_pt = 0.5 * (ee_home + hover)

    # --- human controller ------------------------------------------------------
    ha, hp = s.h_action, s.h_phase
    carrying_h = s.holder == HOLDER_HUMAN
    hand_tgt = jnp.select(
        [ha == H_GRASP, ha == H_WARN, ha == H_WALK],
        [jnp.select([hp == _P_REACH, hp == _P_CARRY], [reach_pt, drop_pt(s.target_tray)], hand_rest),
         hand_warn, hand_away],
        hand_rest)
    head_tgt = jnp.where(ha == H_WALK, head_away, head_home)
    far = (jnp.abs(head - head_home)[1] > 0.05)  # walking back: hand moves at walking pace
    hand_speed = jnp.where((ha == H_WALK) | far, jnp.maximum(actors.human_walk_speed, actors.human_hand_speed),
                           actors.human_hand_speed)
    new_hand = _move(hand, hand_tgt, hand_speed, dt)
    new_head = _move(head, head_tgt, actors.human_walk_speed, dt)
    yaw_tgt = jnp.where((ha == H_LOOK) & (hp == _P_REACH), cfg.look_yaw, 0.0)
    dyaw = jnp.clip(yaw_tgt - s.head_yaw, -actors.human_yaw_speed * dt, actors.human_yaw_speed * dt)
    new_yaw = s.head_yaw + dyaw

    # --- robot controller ------------------------------------------------------
    ra, rp = s.r_action, s.r_phase
    ee_tgt = jnp.select(
        [ra == R_GRASP, ra == R_POINT, ra == R_PLAN],
        [jnp.select([rp == _P_REACH, rp == _P_CARRY], [reach_pt, drop_pt(s.target_tray)], ee_home),
         hover, plan_pt],
        ee_home)
    new_ee = _move(ee, ee_tgt, actors.robot_speed, dt)

    # --- grasps ----------------------------------------------------------------
    h_try = (ha == H_GRASP) & (hp == _P_REACH) & graspable & _near(new_hand, grip, cfg.reach_tol)
    r_try = (ra == R_GRASP) & (rp == _P_REACH) & graspable & _near(new_ee, grip, cfg.reach_tol)
    r_try = r_try & ~h_try  # same substep: the human's hand is there first
    h_ok = h_try & (rnd["h_grasp"] < actors.human_p_grasp)
    r_ok = r_try & (rnd["r_grasp"] < actors.robot_p_grasp)
    h_tray = _choose_tray(rnd["h_tray"], s.correct_tray, actors.human_p_correct, n_trays)
    r_tray = _choose_tray(rnd["r_tray"], s.correct_tray, actors.robot_p_correct, n_trays)
    interfered = r_ok & (ha == H_GRASP) & (hp == _P_REACH)
    holder = jnp.where(h_ok, HOLDER_HUMAN, jnp.where(r_ok, HOLDER_ROBOT, s.holder))
    target_tray = jnp.where(h_ok, h_tray, jnp.where(r_ok, r_tray, s.target_tray))

    # --- releases --------------------------------------------------------------
    h_rel = carrying_h & (hp == _P_CARRY) & _near(new_hand, drop_pt(s.target_tray), cfg.reach_tol)
    carrying_r = s.holder == HOLDER_ROBOT
    r_rel = carrying_r & (((rp == _P_CARRY) & _near(new_ee, drop_pt(s.target_tray), cfg.reach_tol))
                          | (ra == R_CANCEL))
    released = h_rel | r_rel
    last_holder = jnp.where(released, s.holder, s.last_holder)
    holder = jnp.where(released, HOLDER_NONE, holder)
    target_tray = jnp.where(released, -1, target_tray)

    # phases and done flags
    h_failed = h_try & ~h_ok | (interfered)
    hp2 = jnp.select([h_ok, h_failed, h_rel], [_P_CARRY, _P_BACK, _P_BACK], hp)
    look_out = (ha == H_LOOK) & (hp == _P_REACH) & (jnp.abs(new_yaw - cfg.look_yaw) < 1e-4)
    hp2 = jnp.where(look_out, _P_BACK, hp2)
    h_at = jnp.select(
        [ha == H_IDLE, ha == H_WARN, ha == H_WALK, ha == H_LOOK],
        [_near(new_hand, hand_rest, cfg.reach_tol), _near(new_hand, hand_warn, cfg.reach_tol),
         _near(new_head, head_away, cfg.reach_tol) & _near(new_hand, hand_away, cfg.reach_tol),
         (hp == _P_BACK) & (jnp.abs(new_yaw) < 1e-4)],
        False)
    h_hold = jnp.where(h_at, s.h_hold + dt, 0.0)
    hold_need = jnp.select([ha == H_IDLE, ha == H_WARN], [actors.human_idle_hold, actors.human_warn_hold], 0.0)
    h_done_now = (h_failed | h_rel) | (h_at & (h_hold >= hold_need - 1e-6) & (ha != H_GRASP))
    h_done_now = h_done_now & ~s.h_done

    r_failed = r_try & ~r_ok
    rp2 = jnp.select([r_ok, r_failed, r_rel], [_P_CARRY, _P_BACK, _P_BACK], rp)
    r_at = jnp.select(
        [ra == R_IDLE, ra == R_CANCEL, ra == R_POINT, ra == R_PLAN],
        [_near(new_ee, ee_home, cfg.reach_tol), _near(new_ee, ee_home, cfg.reach_tol),
         _near(new_ee, hover, cfg.reach_tol), _near(new_ee, plan_pt, cfg.reach_tol)], False)
    r_done_now = (r_failed | (r_rel & (ra == R_GRASP)) | (r_at & (ra != R_GRASP))) & ~s.r_done

    # --- cube kinematics: attachment and belt ----------------------------------
    hand_v = (new_hand - hand) / dt
    ee_v = (new_ee - ee) / dt
    qpos, qvel = d.qpos, d.qvel
    att_off = jnp.asarray([0.0, 0.0, -h], jnp.float32)
    qpos = jnp.where(holder == HOLDER_HUMAN, new_hand + att_off, jnp.where(holder == HOLDER_ROBOT, new_ee + att_off, qpos))
    qvel = jnp.where(holder == HOLDER_HUMAN, hand_v, jnp.where(holder == HOLDER_ROBOT, ee_v, qvel))
    # a release happens with the holder at rest at the drop point: the cube falls from rest
    qvel = jnp.where(released, jnp.zeros(3, jnp.float32), qvel)
    # belt: stop sensor, wait, drive
    free_now = holder == HOLDER_NONE
    on_belt_now = free_now & at_table & (qpos[0] >= cfg.belt_start - h) & (qpos[0] <= cfg.belt_end + 2 * h) & (
        jnp.abs(qpos[1]) <= cfg.belt_half_width)
    arrive = s.belt_on & ~s.waited & on_belt_now & (qpos[0] >= cfg.stop_x) & ~s.done
    belt_on = s.belt_on & ~arrive
    waited = s.waited | arrive
    wait_timer = jnp.where(~belt_on & waited, s.wait_timer + dt, 0.0)
    restart = ~belt_on & (wait_timer >= s.wait_limit)
    belt_on = belt_on | restart
    belt_v = jnp.where(belt_on, cfg.belt_speed, 0.0)
    qvel = jnp.where(on_belt_now, jnp.stack([belt_v, 0.0 * belt_v, qvel[2]]), qvel)
    qpos = jnp.where(arrive, qpos.at[0].set(cfg.stop_x), qpos)

    d = d.replace(qpos=qpos, qvel=qvel)
    pre = qpos
    d = mjx.step(params.model, d)
    cube = d.qpos
    # the belt is a kinematic conveyor surface: a free cube lying on it moves
    # with it exactly (friction against the belt would otherwise lag it)
    belt_x = jnp.stack([pre[0] + belt_v * dt, pre[1], cube[2]])
    cube = jnp.where(on_belt_now, belt_x, cube)
    d = d.replace(qvel=jnp.where(on_belt_now, jnp.stack([belt_v, 0.0 * belt_v, d.qvel[2]]), d.qvel))
    # keep held cube exactly on the holder (the step integrated gravity)
    cube = jnp.where(holder == HOLDER_HUMAN, new_hand + att_off, jnp.where(holder == HOLDER_ROBOT, new_ee + att_off, cube))
    d = d.replace(qpos=cube)

    # --- outcomes --------------------------------------------------------------
    free_now = holder == HOLDER_NONE
    speed = jnp.sqrt(jnp.sum(d.qvel ** 2))
    resting = free_now & (cube[2] < h + 0.004) & (speed < cfg.rest_speed)  # landed (SceneConfig.rest_speed)
    in_tray = (jnp.abs(cube[0] - tray_x) <= cfg.tray_half) & (jnp.abs(cube[1] - cfg.tray_y) <= cfg.tray_half)
    landed_tray = resting & jnp.any(in_tray)
    tray_k = jnp.argmax(in_tray).astype(jnp.int32)
    on_belt_area = (cube[0] >= cfg.belt_start - 2 * h) & (cube[0] <= cfg.belt_end) & (
        jnp.abs(cube[1]) <= cfg.belt_half_width + h)
    to_bin = free_now & (cube[0] > cfg.belt_end + h) & (jnp.abs(cube[1]) <= cfg.belt_half_width + h)
    dropped = resting & ~jnp.any(in_tray) & ~on_belt_area & ~to_bin
    active = ~s.done
    landed_tray, to_bin, dropped = landed_tray & active, to_bin & active, dropped & active
    outcome = landed_tray | to_bin | dropped
    success = landed_tray & (tray_k == s.correct_tray)
    fail = outcome & ~success
    n_success = s.n_success + success.astype(jnp.int32)
    n_fail = s.n_fail + fail.astype(jnp.int32)
    by = jnp.where(outcome & ~to_bin, last_holder, HOLDER_NONE)
    n_sh = s.n_success_human + (success & (by == HOLDER_HUMAN)).astype(jnp.int32)
    n_sr = s.n_success_robot + (success & (by == HOLDER_ROBOT)).astype(jnp.int32)
    tray_load = s.tray_load + (landed_tray & (jnp.arange(n_trays) == tray_k)).astype(jnp.int32)
    bin_load = s.bin_load + (to_bin | dropped).astype(jnp.int32)
    subtask = s.subtask + outcome.astype(jnp.int32)
    t_succ = outcome & (n_success >= task.global_success)
    t_fail = outcome & ~t_succ & ((n_fail >= task.global_fail) | (subtask >= task.n_subtasks))
    done = s.done | t_succ | t_fail

    # an outcome ends reaches in progress (the cube is gone)
    h_end = outcome & (ha == H_GRASP) & (hp2 == _P_REACH)
    r_end = outcome & (ra == R_GRASP) & (rp2 == _P_REACH)
    hp2 = jnp.where(h_end, _P_BACK, hp2)
    rp2 = jnp.where(r_end, _P_BACK, rp2)
    h_done_now = h_done_now | (h_end & ~s.h_done)
    r_done_now = r_done_now | (r_end & ~s.r_done)

    # respawn the next cube
    nxt = jnp.minimum(subtask, task.n_subtasks - 1)
    colour = jnp.where(outcome, params.colour_order[nxt], s.colour)
    correct = jnp.where(outcome, params.rules[s.task_id, nxt, colour], s.correct_tray)
    respawn = outcome & ~done
    start = jnp.asarray(cfg.cube_start, jnp.float32)
    park = jnp.asarray([cfg.belt_start - 0.5, 0.0, h], jnp.float32)
    cube = jnp.where(respawn, start, jnp.where(outcome & done, park, cube))
    qvel = jnp.where(outcome, jnp.zeros(3, jnp.float32), d.qvel)
    d = d.replace(qpos=cube, qvel=qvel)
    belt_on = jnp.where(outcome, respawn, belt_on)
    waited = jnp.where(outcome, False, waited)
    wait_timer = jnp.where(outcome, 0.0, wait_timer)
    last_holder = jnp.where(outcome, HOLDER_NONE, last_holder)

    ev = Events(
        subtask_success=ev.subtask_success | success,
        subtask_fail=ev.subtask_fail | fail,
        tray_update=ev.tray_update | landed_tray,
        to_bin=ev.to_bin | to_bin,
        dropped=ev.dropped | dropped,
        outcome_tray=jnp.where(landed_tray, tray_k, ev.outcome_tray),
        placed_by=jnp.where(outcome, by, ev.placed_by),
        task_success=ev.task_success | t_succ,
        task_fail=ev.task_fail | t_fail,
        human_done=ev.human_done | h_done_now,
        robot_done=ev.robot_done | r_done_now,
        human_grasped=ev.human_grasped | h_ok,
        human_grasp_failed=ev.human_grasp_failed | h_failed,
        robot_grasped=ev.robot_grasped | r_ok,
        robot_grasp_failed=ev.robot_grasp_failed | r_failed,
        robot_interfered=ev.robot_interfered | interfered,
        cube_arrived=ev.cube_arrived | arrive,
    )
    s = dataclasses.replace(
        s, data=d, mocap_pos=jnp.stack([new_hand, new_head, new_ee]),
        mocap_quat=s.mocap_quat.at[1].set(_yaw_quat(new_yaw)), t=s.t + dt, colour=colour,
        correct_tray=correct, subtask=subtask,
        belt_on=belt_on, waited=waited, wait_timer=wait_timer, holder=holder,
        last_holder=last_holder, target_tray=target_tray, hand_vel=hand_v, ee_vel=ee_v,
        head_yaw=new_yaw, head_yaw_rate=dyaw / dt,
        h_phase=hp2, h_timer=s.h_timer + dt, h_hold=h_hold, h_done=s.h_done | h_done_now,
        r_phase=rp2, r_timer=s.r_timer + dt, r_done=s.r_done | r_done_now,
        n_success=n_success, n_fail=n_fail, n_success_human=n_sh, n_success_robot=n_sr,
        tray_load=tray_load, bin_load=bin_load, done=done,
        task_success=s.task_success | t_succ,
    )
    return s, ev


def env_step(key: jax.Array, params: SceneParams, actors: ActorParams, state: PhysState,
             human_action, robot_action):
    """Advance one control tick (``cfg.n_substeps`` MJX steps).

    ``human_action`` / ``robot_action``: int32 scalars; a code in [0, 5)
    (re)starts that action now, ``NO_CHANGE`` continues the running one.
    Returns ``(state, events)``; ``state.events`` holds the same events. A
    finished task (``state.done``) stays frozen and reports no events.
    """
    cfg = params.cfg
    human_action = jnp.asarray(human_action, jnp.int32)
    robot_action = jnp.asarray(robot_action, jnp.int32)
    k = jax.random.split(key, 4)
    rnd = {n: jax.random.uniform(kk) for n, kk in zip(("h_grasp", "h_tray", "r_grasp", "r_tray"), k)}

    s = state
    ha, hp, ht, hh, hd = _start(s.h_action, s.h_phase, s.h_timer, s.h_hold, s.h_done, human_action, H_GRASP)
    ra, rp, rt, _, rd = _start(s.r_action, s.r_phase, s.r_timer, None, s.r_done, robot_action, R_GRASP)
    # a human who restarts graspAttempt while carrying keeps carrying
    hp = jnp.where((human_action == H_GRASP) & (s.holder == HOLDER_HUMAN), _P_CARRY, hp)
    rp = jnp.where((robot_action == R_GRASP) & (s.holder == HOLDER_ROBOT), _P_CARRY, rp)
    s0 = dataclasses.replace(s, h_action=ha, h_phase=hp, h_timer=ht, h_hold=hh, h_done=hd,
                             r_action=ra, r_phase=rp, r_timer=rt, r_done=rd)

    def body(carry, _):
        st, ev = carry
        return _substep(params, actors, rnd, st, ev), None

    (s1, ev), _ = jax.lax.scan(body, (s0, _no_events(cfg.n_trays)), None, length=cfg.n_substeps,
                               unroll=cfg.substep_unroll)
    s1 = dataclasses.replace(s1, events=ev)
    frozen = jax.tree.map(lambda a, b: jnp.where(state.done, a, b),
                          dataclasses.replace(state, events=_no_events(cfg.n_trays)), s1)
    return frozen, frozen.events
