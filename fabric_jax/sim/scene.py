"""The conveyor-belt collaboration scene: MJCF built from a config, loaded into MJX.

World frame (metres): x along the belt (cubes travel +x), y from the human
(-y side) to the robot (+y side), z up; the table top is z = 0.

Scene and MJX choices (for speed; see ``benchmarks/bench_physics.py``):

- **One contact pair.** The table is a plane; the belt, the trays and the
  uninspected bin are regions of it, flush with the table (a recessed belt,
  trays and bin as marked areas with visual-only rims). The cube's collider is
  a sphere of the cube's half size paired with the plane: ``npair = 1``, at
  most one contact (plane-sphere is MJX's cheapest collider). Every other geom
  has ``contype = conaffinity = 0`` (visual only).
- **Cube on three slide joints** (x, y, z; no rotation): 3 dofs, no free-joint
  quaternion. A cube sphere-collider on slide joints behaves like an upright
  box on the plane. Gravity and the contact decide how the cube lands when it
  is released above a tray and how it comes to rest.
- **Belt** drives the cube by setting its x velocity while it lies free on the
  belt region and the belt runs (``physics.py``); the stop sensor at the pick
  zone stops the belt for the wait time; afterwards the belt runs the cube
  past its end into the bin.
- **Hand, head and robot end-effector are mocap bodies** moved kinematically
  toward action targets at per-actor speeds (durations follow from distances
  and speeds). The head's yaw is its mocap quaternion. They collide with
  nothing, so the physics model leaves them out (their poses are state).
- **Suction / grip is a kinematic attachment:** while held, the cube's qpos
  follows the holder and its qvel equals the holder's velocity (no weld
  equality: nothing for the constraint solver to do).

``SceneConfig`` is static, validated Python config; ``build_mjcf(cfg)`` writes
the MJCF (``physics_mjcf(cfg)``: only the cube, the table and their contact, what
MJX steps); ``load_scene(cfg, task_cfg)`` returns ``SceneParams``, the pytree the
jitted environment takes (the MJX model, the task rule arrays, and the static
configs as metadata).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import struct
from fabric_jax.sim.tasks import TaskConfig, TaskConfigError, default_task_config

__all__ = [
    "SceneConfig",
    "SceneConfigError",
    "SceneParams",
    "build_mjcf",
    "physics_mjcf",
    "load_scene",
    "HUMAN_ACTIONS",
    "ROBOT_ACTIONS",
]

# Action names and their integer codes (human MDP order; A-POMDP order).
HUMAN_ACTIONS = ("graspAttempt", "lookAround", "idle", "walkAway", "warnRobot")
ROBOT_ACTIONS = ("idle", "grasp", "cancel", "point", "graspPlanning")
SOLVERS = ("Newton", "CG")  # the MuJoCo constraint solvers the scene may use (MJX has both)
# the cube-table contact's parameters: "mujoco" = MuJoCo's defaults (solref 0.02 1, solimp 0.9 0.95 0.001 0.5 2;
# the scene every calibration was measured in); "matched" = scaled to a coarser timestep so that the contact's
# response per unit time and the cube's rest depth are the 10 x 0.01 s scene's, as far as the timestep allows
# (MATCHED_CONTACT; tests/test_mjx_physics_model.py)
CONTACTS = ("mujoco", "matched")
# "matched" contact per timestep (s): MuJoCo's direct stiffness / damping (negative solref: -K, -B) and a constant
# impedance D (solimp D D ...). At 0.02 s MuJoCo turns solref="0.02 1" into a time constant of 2 steps (0.04 s): the
# recovery from the impact's penetration takes twice as long and a cube released above a tray rests ~0.21 s later
# than at 0.01 s. Here B = 1/dt (the impact's velocity damped in one step, as the 0.01 s scene's contact does),
# K = beta D / dt^2 with 1 - beta = 0.755^(dt / 0.01 s) (the 0.01 s scene's penetration decay per unit time) and D
# so that the cube rests as deep (0.41 vs 0.37 mm). A faster recovery is out of reach at 0.02 s: one free-flight
# step penetrates up to 31 mm (16 mm at 0.01 s) and a stiffer K launches the cube off the unilateral contact
# (it hops or never settles). What is left: released cubes come to rest ~0.10 s (1 tick) later than at 0.01 s
# (tests/test_mjx_physics_model.py). Not the paper default: on the grid (bench_mjx_grid --compare-scene, 3 x 16 x 90,
# same keys) 5 x 0.02 s gives +0.37 decisions per task (pooled z 4.6) and -0.009 task success (z -2.7) against
# 10 x 0.01 s, with this contact as with MuJoCo's alike. The cause is the landing test (a free cube at table height
# slower than the rest speed has landed), not the contact's fit: the cube meets the table at the same time at both
# steps, but the soft contact's recovery from the impact's penetration, which the test waits out, is slower at 0.02 s
# whatever the contact, so at 0.01 m/s every placement read landed +1.0 tick late on average (env_step, human and
# robot placements at 31 speeds x 3 trays each: +1.04 / +1.25 ticks, 85 / 92 % of them late) and the reactive
# robot's grasp-and-place, ~3.1 s at 10 x 0.01 s, overran its 3.2 s decision step (one more decision). "rest_speed":
# the matched scene's landing threshold (m/s), fitted on those placements: -0.03 / +0.08 ticks (31 / 23 % of single
# placements one tick off, either way). Left: 13 % of robot releases come a tick late (each carry phase ends at the
# end of the substep it reaches its target in), and holds (idle, warning) end up to one substep early.
# With it, the grid check (3 x 16 x 90, same keys): utility -0.0002 (z -0.00), task success +0.0005 (z +0.23),
# decisions per task -0.056 (z -1.25), 20 % of tasks differing (54 % before). Still not the paper default.
MATCHED_CONTACT = {0.02: dict(solref=(-1029.0, -50.0), solimp=(0.957, 0.957, 0.001, 0.5, 2.0), rest_speed=0.2)}
# m/s: a free cube at table height slower than this has landed (MuJoCo's contact; "matched": its own rest_speed)
REST_SPEED = 0.01


class SceneConfigError(ValueError):
    """A scene configuration is invalid; the message names the field."""


Vec3 = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Geometry, belt timing and physics settings (SI units: m, s, rad).

    Trays lie in a row at ``tray_y`` with centres ``tray_x``; the bin spans
    ``[belt_end, belt_end + bin_length]`` along x. ``control_dt`` is one
    environment tick, ``n_substeps`` physics steps of ``timestep`` each; ``substep_unroll`` of
    them are unrolled in the compiled tick (the same computation; fewer loop iterations on a GPU).
    """

    # physics
    timestep: float = 0.01
    n_substeps: int = 10
    solver_iterations: int = 2
    # MuJoCo's constraint solver: "Newton" (a Cholesky of the nv x nv Hessian per iteration: on a GPU at width
    # 28,800 the batched 3x3 potrf/trsm kernels are ~38 % of a physics step) or "CG" (no factorisation)
    solver: str = "Newton"
    # substeps of a control tick unrolled in the compiled program (1 = a loop; n_substeps = no loop):
    # the same computation (XLA may fuse across substeps: floats can differ in the last bits),
    # fewer dependent loop iterations on a GPU, a longer compile
    substep_unroll: int = 1
    # the cube-table contact's parameters (CONTACTS): "matched" needs a timestep of MATCHED_CONTACT
    contact: str = "mujoco"
    # belt
    belt_start: float = -0.8
    belt_end: float = 0.6
    belt_half_width: float = 0.1
    belt_speed: float = 0.2
    stop_x: float = 0.0  # stop sensor = centre of the pick zone
    pick_half_length: float = 0.15
    wait_time: float = 10.0  # belt stop at the sensor before the cube runs on
    bin_length: float = 0.3
    # cube
    cube_half: float = 0.025
    cube_mass: float = 0.1
    carry_height: float = 0.12  # cube bottom above the table while carried
    # trays
    tray_x: tuple[float, ...] = (-0.3, 0.0, 0.3)
    tray_y: float = 0.3
    tray_half: float = 0.08
    # human
    hand_rest: Vec3 = (0.0, -0.40, 0.10)
    hand_warn: Vec3 = (0.0, -0.35, 0.50)
    head_pos: Vec3 = (0.0, -0.60, 0.45)
    away_offset_y: float = -1.2  # walkAway moves hand and head by this in y
    look_yaw: float = 1.0  # head yaw (rad) reached by lookAround
    # robot
    ee_home: Vec3 = (0.0, 0.55, 0.30)
    hover_height: float = 0.15  # graspPlanning / point: effector above the cube
    # sensing geometry
    workspace_x: tuple[float, float] = (-0.9, 0.9)
    workspace_y: tuple[float, float] = (-0.8, 0.8)
    reach_tol: float = 0.01  # a controller target counts as reached within this

    def __post_init__(self):
        self.validate()

    @property
    def control_dt(self) -> float:
        return self.timestep * self.n_substeps

    @property
    def rest_speed(self) -> float:
        """m/s: a free cube at table height slower than this has landed (``REST_SPEED``; the matched contact's
        ``rest_speed`` with ``contact="matched"``)."""
        if self.contact == "matched":
            return MATCHED_CONTACT[_matched_step(self.timestep)]["rest_speed"]
        return REST_SPEED

    @property
    def n_trays(self) -> int:
        return len(self.tray_x)

    @property
    def cube_start(self) -> Vec3:
        return (self.belt_start + self.cube_half, 0.0, self.cube_half)

    @property
    def head_away(self) -> Vec3:
        return (self.head_pos[0], self.head_pos[1] + self.away_offset_y, self.head_pos[2])

    @property
    def hand_away(self) -> Vec3:
        return (self.hand_rest[0], self.hand_rest[1] + self.away_offset_y, self.hand_rest[2])

    def validate(self) -> None:
        def bad(field, msg):
            raise SceneConfigError(f"SceneConfig: field '{field}': {msg}")

        def finite(v):
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        for f in ("timestep", "belt_speed", "wait_time", "cube_half", "cube_mass", "carry_height",
                  "tray_half", "pick_half_length", "bin_length", "hover_height", "reach_tol",
                  "belt_half_width"):
            v = getattr(self, f)
            if not finite(v) or v <= 0:
                bad(f, f"must be a finite value > 0, got {v!r}")
        for f in ("belt_start", "belt_end", "stop_x", "tray_y", "away_offset_y", "look_yaw"):
            if not finite(getattr(self, f)):
                bad(f, f"must be finite, got {getattr(self, f)!r}")
        for f in ("n_substeps", "solver_iterations"):
            v = getattr(self, f)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                bad(f, f"must be a positive integer, got {v!r}")
        for f in ("hand_rest", "hand_warn", "head_pos", "ee_home", "workspace_x", "workspace_y"):
            v = getattr(self, f)
            if not all(finite(x) for x in v):
                bad(f, f"must hold finite numbers, got {v!r}")
        if self.solver not in SOLVERS:
            bad("solver", f"must be one of {SOLVERS}, got {self.solver!r}")
        if self.contact not in CONTACTS:
            bad("contact", f"must be one of {CONTACTS}, got {self.contact!r}")
        if self.contact == "matched" and _matched_step(self.timestep) is None:
            bad("contact", f"'matched' is fitted for timestep(s) {sorted(MATCHED_CONTACT)} s only, got timestep "
                           f"{self.timestep!r} (e.g. n_substeps=5, timestep=0.02)")
        if not isinstance(self.substep_unroll, int) or isinstance(self.substep_unroll, bool) or not (
                1 <= self.substep_unroll <= self.n_substeps):
            bad("substep_unroll", f"must be an integer in [1, n_substeps={self.n_substeps}], got {self.substep_unroll!r}")
        if not self.belt_start < self.stop_x < self.belt_end:
            bad("stop_x", f"{self.stop_x} must lie on the belt ({self.belt_start}, {self.belt_end})")
        if len(self.tray_x) < 1 or not all(finite(x) for x in self.tray_x):
            bad("tray_x", f"needs at least one finite tray position, got {self.tray_x!r}")
        if self.tray_half <= self.cube_half:
            bad("tray_half", f"{self.tray_half} must exceed cube_half={self.cube_half}")
        if abs(self.tray_y) - self.tray_half <= self.belt_half_width:
            bad("tray_y", f"trays at y={self.tray_y} overlap the belt (half width {self.belt_half_width})")
        xs = sorted(self.tray_x)
        if any(b - a < 2 * self.tray_half for a, b in zip(xs, xs[1:])):
            bad("tray_x", f"trays overlap (half size {self.tray_half}): {self.tray_x}")
        if self.timestep > 0.02:
            bad("timestep", f"{self.timestep} s is too coarse for the contact (max 0.02 s)")
        if self.carry_height <= self.cube_half:
            bad("carry_height", f"{self.carry_height} must exceed cube_half={self.cube_half}")

    def replace(self, **changes: Any) -> "SceneConfig":
        return dataclasses.replace(self, **changes)


def _f(*v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _matched_step(timestep: float):
    """The MATCHED_CONTACT key equal to ``timestep`` (to 1e-9 s), else None."""
    return next((k for k in MATCHED_CONTACT if abs(k - timestep) <= 1e-9), None)


def _pair_xml(cfg: SceneConfig) -> str:
    """The cube-table contact pair (the one contact of the scene)."""
    extra = ""
    if cfg.contact == "matched":
        c = MATCHED_CONTACT[_matched_step(cfg.timestep)]
        extra = f' solref="{_f(*c["solref"])}" solimp="{_f(*c["solimp"])}"'
    return ('    <pair name="cube_table" geom1="table" geom2="cube_collider" condim="3" '
            f'friction="1 1 0.005 0.0001 0.0001"{extra}/>')


def build_mjcf(cfg: SceneConfig) -> str:
    """The scene as an MJCF string (one contact pair; see the module doc): every body and geom,
    for viewers and rendering (``mj_model``); the physics runs ``physics_mjcf``."""
    belt_len = cfg.belt_end - cfg.belt_start
    belt_cx = 0.5 * (cfg.belt_start + cfg.belt_end)
    bin_cx = cfg.belt_end + 0.5 * cfg.bin_length
    trays = "\n".join(
        f'    <geom name="tray_{k}" type="box" pos="{_f(x, cfg.tray_y, 0.001)}" '
        f'size="{_f(cfg.tray_half, cfg.tray_half, 0.001)}" rgba="0.3 0.3 0.8 1"/>'
        for k, x in enumerate(cfg.tray_x)
    )
    h = cfg.cube_half
    return f"""<mujoco model="fabric_conveyor">
{_option_xml(cfg)}
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <geom name="table" type="plane" size="2 2 0.05" rgba="0.8 0.8 0.8 1"/>
    <geom name="belt" type="box" pos="{_f(belt_cx, 0, 0.0005)}" size="{_f(belt_len / 2, cfg.belt_half_width, 0.0005)}" rgba="0.2 0.2 0.2 1"/>
    <geom name="bin" type="box" pos="{_f(bin_cx, 0, 0.0005)}" size="{_f(cfg.bin_length / 2, cfg.belt_half_width, 0.0005)}" rgba="0.6 0.2 0.2 1"/>
{trays}
    <site name="stop_sensor" pos="{_f(cfg.stop_x, 0, 0.01)}" size="0.01"/>
    <site name="pick_zone" type="box" pos="{_f(cfg.stop_x, 0, 0.001)}" size="{_f(cfg.pick_half_length, cfg.belt_half_width, 0.001)}" rgba="0 1 0 0.2"/>
    <body name="cube">
      <joint name="cube_x" type="slide" axis="1 0 0" damping="0.01"/>
      <joint name="cube_y" type="slide" axis="0 1 0" damping="0.01"/>
      <joint name="cube_z" type="slide" axis="0 0 1" damping="0.01"/>
      <geom name="cube_collider" type="sphere" size="{_f(h)}" mass="{_f(cfg.cube_mass)}" rgba="0 0 0 0"/>
      <geom name="cube" type="box" size="{_f(h, h, h)}" mass="0" rgba="0.9 0.1 0.1 1"/>
    </body>
    <body name="hand" mocap="true" pos="{_f(*cfg.hand_rest)}">
      <geom name="hand" type="sphere" size="0.04" rgba="0.9 0.7 0.5 1"/>
    </body>
    <body name="head" mocap="true" pos="{_f(*cfg.head_pos)}">
      <geom name="head" type="sphere" size="0.1" rgba="0.9 0.7 0.5 1"/>
      <geom name="nose" type="box" pos="0 0.1 0" size="0.02 0.03 0.02" rgba="0.9 0.5 0.4 1"/>
    </body>
    <body name="effector" mocap="true" pos="{_f(*cfg.ee_home)}">
      <geom name="suction" type="cylinder" size="0.02 0.03" rgba="0.5 0.5 0.5 1"/>
    </body>
  </worldbody>
  <contact>
{_pair_xml(cfg)}
  </contact>
</mujoco>
"""


@struct.dataclass
class SceneParams:
    """What the jitted environment needs (a pytree: ``model``, ``rules``, ``colour_order`` are leaves;
    ``cfg``, ``task``, ``npair`` are static metadata, hashed into the treedef)."""

    model: Any                # mjx.Model of ``physics_mjcf(cfg)`` (the cube and the table)
    rules: jax.Array          # (n_tasks, n_subtasks, n_colours) int32: tray of each colour per subtask
    colour_order: jax.Array   # (n_subtasks,) int32: colour of each cube in turn
    cfg: SceneConfig = struct.static_field()   # geometry / physics settings (hashable)
    task: TaskConfig = struct.static_field()   # task rules (hashable)
    npair: int = struct.static_field()         # contact pairs in the model (static count)

    @property
    def n_subtasks(self) -> int:
        return self.task.n_subtasks


def _option_xml(cfg: SceneConfig) -> str:
    return f"""  <compiler angle="radian"/>
  <option timestep="{_f(cfg.timestep)}" integrator="Euler" cone="pyramidal" solver="{cfg.solver}"
          iterations="{cfg.solver_iterations}" ls_iterations="{cfg.solver_iterations}">
    <flag eulerdamp="disable"/>
  </option>"""


def physics_mjcf(cfg: SceneConfig) -> str:
    """The part of the scene the physics needs, as MJCF: the table plane and the cube on its three
    slide joints with its sphere collider, and their contact pair.

    The other geoms, the sites and the mocap bodies of ``build_mjcf`` collide with nothing and
    carry no mass, so they change no dynamics; MJX would still compute their kinematics every
    step (about 15 % of ``mjx.step``). The hand, head and effector poses live in ``PhysState``
    (``mocap_pos`` / ``mocap_quat``) instead. Same cube mass, inertia, joints, contact and options.
    """
    h = cfg.cube_half
    return f"""<mujoco model="fabric_conveyor_physics">
{_option_xml(cfg)}
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <geom name="table" type="plane" size="2 2 0.05"/>
    <body name="cube">
      <joint name="cube_x" type="slide" axis="1 0 0" damping="0.01"/>
      <joint name="cube_y" type="slide" axis="0 1 0" damping="0.01"/>
      <joint name="cube_z" type="slide" axis="0 0 1" damping="0.01"/>
      <geom name="cube_collider" type="sphere" size="{_f(h)}" mass="{_f(cfg.cube_mass)}"/>
    </body>
  </worldbody>
  <contact>
{_pair_xml(cfg)}
  </contact>
</mujoco>
"""


def load_scene(cfg: SceneConfig | None = None, task: TaskConfig | None = None):
    """Build the MJCF, compile it with MuJoCo and put it on the device with MJX.

    Returns ``SceneParams``. Raises ``SceneConfigError``/``TaskConfigError`` on
    bad config (naming the field) before anything is compiled.
    """
    import mujoco
    from mujoco import mjx

    cfg = SceneConfig() if cfg is None else cfg
    task = default_task_config() if task is None else task
    if not isinstance(cfg, SceneConfig):
        raise SceneConfigError(f"load_scene: 'cfg' must be a SceneConfig, got {type(cfg).__name__}")
    if not isinstance(task, TaskConfig):
        raise TaskConfigError(f"load_scene: 'task' must be a TaskConfig, got {type(task).__name__}")
    cfg.validate()
    task.validate()
    if task.n_trays != cfg.n_trays:
        raise SceneConfigError(
            f"SceneConfig: field 'tray_x': {cfg.n_trays} trays in the scene, "
            f"the task config names {task.n_trays} ({task.trays})")
    mj = mujoco.MjModel.from_xml_string(physics_mjcf(cfg))
    m = mjx.put_model(mj, impl="jax")
    return SceneParams(
        model=m,
        rules=jnp.asarray(task.rules_array()),
        colour_order=jnp.asarray(np.asarray(task.colour_order, np.int32)),
        cfg=cfg,
        task=task,
        npair=int(mj.npair),
    )


def mj_model(cfg: SceneConfig | None = None):
    """The compiled ``mujoco.MjModel`` (for viewers and checks)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(build_mjcf(SceneConfig() if cfg is None else cfg))
