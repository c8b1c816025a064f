"""The physics model MJX steps (``scene.physics_mjcf``: the cube and the table) has the same
dynamics as the full scene (``build_mjcf``: visual geoms, sites, mocap bodies): the same cube
inertia, joints, contact and options, and the same trajectories under MuJoCo's own stepper.
No JAX compile: MuJoCo's C stepper on both models."""

import mujoco
import numpy as np
import pytest

from fabric_jax.sim.scene import SceneConfig, build_mjcf, physics_mjcf

CFGS = [SceneConfig(), SceneConfig(tray_x=(0.0,), cube_half=0.03, cube_mass=0.2, timestep=0.005, n_substeps=20)]


def _starts(cfg):
    """(qpos, qvel) of a drop onto a tray, a throw onto the table and a slide at belt speed."""
    h = cfg.cube_half
    return [((cfg.tray_x[0], cfg.tray_y, cfg.carry_height + h), (0.0, 0.0, 0.0)),
            ((0.5, -0.5, 0.3), (0.1, -0.2, 0.5)),
            ((cfg.stop_x, 0.0, h), (cfg.belt_speed, 0.0, 0.0))]


def _side_by_side(m1, m2, qpos, qvel, steps=150, move_mocap=False):
    """Step ``m1`` and ``m2`` from the same (qpos, qvel) with MuJoCo's C stepper; yields (step, data1, data2)
    after each step. ``move_mocap``: ``m1``'s mocap bodies move meanwhile (they touch nothing)."""
    d1, d2 = mujoco.MjData(m1), mujoco.MjData(m2)
    for d in (d1, d2):
        d.qpos[:], d.qvel[:] = qpos, qvel
    for i in range(steps):
        if move_mocap:
            d1.mocap_pos[:] = d1.mocap_pos + 0.001 * np.array([1.0, -1.0, 0.5])
        mujoco.mj_step(m1, d1)
        mujoco.mj_step(m2, d2)
        yield i, d1, d2


def _models(cfg):
    return (mujoco.MjModel.from_xml_string(build_mjcf(cfg)), mujoco.MjModel.from_xml_string(physics_mjcf(cfg)))


@pytest.mark.parametrize("cfg", CFGS)
def test_physics_model_keeps_the_cube_its_contact_and_options(cfg):
    full, slim = _models(cfg)
    assert (slim.nbody, slim.ngeom, slim.nsite, slim.nmocap, slim.npair) == (2, 2, 0, 0, 1)
    assert (full.nq, full.nv, full.npair) == (slim.nq, slim.nv, slim.npair) == (3, 3, 1)
    cube_f, cube_s = full.body("cube").id, slim.body("cube").id
    for f in ("body_mass", "body_inertia", "body_ipos", "body_pos"):
        np.testing.assert_array_equal(getattr(full, f)[cube_f], getattr(slim, f)[cube_s], err_msg=f)
    for f in ("dof_damping", "dof_armature", "dof_frictionloss", "jnt_axis", "jnt_type", "qpos0"):
        np.testing.assert_array_equal(getattr(full, f), getattr(slim, f), err_msg=f)
    for f in ("pair_friction", "pair_dim", "pair_solref", "pair_solimp", "pair_margin", "pair_gap"):
        np.testing.assert_array_equal(getattr(full, f), getattr(slim, f), err_msg=f)
    col_f, col_s = full.geom("cube_collider").id, slim.geom("cube_collider").id
    np.testing.assert_array_equal(full.geom_size[col_f], slim.geom_size[col_s])
    np.testing.assert_array_equal(full.geom_size[full.geom("table").id], slim.geom_size[slim.geom("table").id])
    for f in ("timestep", "gravity", "iterations", "ls_iterations", "integrator", "cone", "disableflags", "solver"):
        np.testing.assert_array_equal(getattr(full.opt, f), getattr(slim.opt, f), err_msg=f)


@pytest.mark.parametrize("cfg", CFGS)
def test_physics_model_steps_like_the_full_scene(cfg):
    """Drops (onto a tray, onto the table, sliding with a belt speed) give the same qpos/qvel,
    step by step, with the mocap bodies moving in the full scene meanwhile."""
    full, slim = _models(cfg)
    h = cfg.cube_half
    for qpos, qvel in _starts(cfg):
        moved = 0.0
        for i, df, ds in _side_by_side(full, slim, qpos, qvel, move_mocap=True):
            np.testing.assert_array_equal(df.qpos, ds.qpos, err_msg=f"step {i} from {qpos}")
            np.testing.assert_array_equal(df.qvel, ds.qvel, err_msg=f"step {i} from {qpos}")
            moved = max(moved, float(np.abs(ds.qpos - np.asarray(qpos)).max()))
        assert moved > 1e-3  # the cube fell or slid: the comparison saw dynamics, not a resting state
        assert ds.qpos[2] == pytest.approx(h, abs=0.005)  # and came to rest on the table


def test_cg_solver_lands_and_slides_the_cube_like_newton():
    """``SceneConfig.solver="CG"`` (no Cholesky per iteration: the GPU lever of issue 19) sets MuJoCo's CG
    solver and moves the cube as Newton does at the scene's 2 iterations: a drop onto a tray, a throw onto
    the table and a slide at belt speed end within 1 mm of Newton's, and every step within 5 mm."""
    newton = mujoco.MjModel.from_xml_string(physics_mjcf(SceneConfig()))
    cg = mujoco.MjModel.from_xml_string(physics_mjcf(SceneConfig(solver="CG")))
    assert newton.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON and cg.opt.solver == mujoco.mjtSolver.mjSOL_CG
    cfg = SceneConfig()
    h = cfg.cube_half
    for qpos, qvel in _starts(cfg):
        worst = 0.0
        for _, dn, dc in _side_by_side(newton, cg, qpos, qvel):
            worst = max(worst, float(np.abs(dn.qpos - dc.qpos).max()))
        assert worst < 5e-3, (qpos, worst)
        np.testing.assert_allclose(dc.qpos, dn.qpos, atol=1e-3, err_msg=str(qpos))
        assert dc.qpos[2] == pytest.approx(h, abs=0.005)  # CG's cube comes to rest on the table too


def test_cg_at_five_substeps_rests_a_released_cube_at_most_two_ticks_later():
    """``sim.physics_solver=CG``, ``sim.physics_substeps=5`` with MuJoCo's contact (5 steps of 0.02 s per 0.1 s
    control tick) against the default (Newton, 10 x 0.01 s) on a cube released from rest above a tray
    (how both actors place). At 0.02 s MuJoCo softens the contact (its time constant is kept >= 2 steps), so
    the cube sinks deeper on impact and comes to rest later: at most 2 control ticks (0.2 s), within 1 mm of
    the same place; CG alone changes nothing here (test_cg_solver_lands_and_slides_the_cube_like_newton).
    ``contact="matched"`` halves that delay (test_matched_contact_halves_the_landing_delay_left_at_five_substeps)."""
    ref = mujoco.MjModel.from_xml_string(physics_mjcf(SceneConfig()))
    fast = mujoco.MjModel.from_xml_string(physics_mjcf(SceneConfig(solver="CG", n_substeps=5, timestep=0.02)))
    cfg = SceneConfig()
    h = cfg.cube_half
    for x in cfg.tray_x:
        d1, d2 = mujoco.MjData(ref), mujoco.MjData(fast)
        for d in (d1, d2):
            d.qpos[:] = (x, cfg.tray_y, cfg.carry_height + h)
        rest = [None, None]  # the first control tick at rest on the tray (the simulator's landing test)
        for tick in range(10):
            for _ in range(10):
                mujoco.mj_step(ref, d1)
            for _ in range(5):
                mujoco.mj_step(fast, d2)
            for i, d in enumerate((d1, d2)):
                if rest[i] is None and d.qpos[2] < h + 0.004 and np.linalg.norm(d.qvel) < 0.01:
                    rest[i] = tick
        assert None not in rest and 0 <= rest[1] - rest[0] <= 2, rest
        np.testing.assert_allclose(d2.qpos, d1.qpos, atol=1e-3)


# --- a 5 x 0.02 s scene for the paper grid (issue 19): SceneConfig.contact="matched" ---------------------------------

PAPER = SceneConfig(solver="CG")  # the paper experiment's physics: 10 x 0.01 s, CG, MuJoCo's contact
FIVE = SceneConfig(solver="CG", n_substeps=5, timestep=0.02)  # MuJoCo's contact at 0.02 s
MATCHED = FIVE.replace(contact="matched")
_CARRY_Z = np.linspace(0.111, 0.118, 36)  # cube bottom where the carry controllers release (within reach_tol)
_REST_Z = 0.004  # physics.py's landing test: a free cube this close to the table and slower than cfg.rest_speed


def _model(cfg, **pair):
    xml = physics_mjcf(cfg)
    if pair:
        attrs = "".join(f' {k}="{" ".join(f"{float(x):.8g}" for x in v)}"' for k, v in pair.items())
        xml = xml.replace('condim="3"', 'condim="3"' + attrs)
    return mujoco.MjModel.from_xml_string(xml)


def _drop(m, cfg, z0, seconds, rest_speed=0.01):
    """A cube released from rest with its bottom ``z0`` above a tray, stepped ``seconds``: (the physics step after
    which physics.py's landing test first holds, or None; bottom heights (m) after each step). ``rest_speed``: the
    test's speed (m/s; 0.01 is MuJoCo's contact's, ``SceneConfig.rest_speed``)."""
    d = mujoco.MjData(m)
    d.qpos[:] = (cfg.tray_x[0], cfg.tray_y, z0 + cfg.cube_half)
    landed, zs = None, []
    for i in range(int(round(seconds / cfg.timestep))):
        mujoco.mj_step(m, d)
        zs.append(d.qpos[2] - cfg.cube_half)
        if landed is None and zs[-1] < _REST_Z and np.linalg.norm(d.qvel) < rest_speed:
            landed = i
    return landed, np.asarray(zs), d.qpos.copy()


@pytest.fixture(scope="module")
def drops():
    """Per scene: landing delays (s, release to the landing step's end) from the carry heights, rest depth (m) and
    the bottom's range over 1.5-3 s (m), the highest rebound above rest after the first contact (m)."""
    out = {}
    for name, cfg in (("paper", PAPER), ("five", FIVE), ("matched", MATCHED)):
        m = _model(cfg)
        delays = [(_drop(m, cfg, z, 1.0)[0] + 1) * cfg.timestep for z in _CARRY_Z]
        _, zs, q = _drop(m, cfg, 0.12, 3.0)
        tail = zs[int(round(1.5 / cfg.timestep)):]
        first = int(np.argmax(zs < 0))
        out[name] = dict(delay=float(np.mean(delays)), rest=float(tail.mean()), chatter=float(np.ptp(tail)),
                         rebound=float(zs[first:].max() - tail.mean()), xy=q[:2])
    return out


def test_matched_contact_rests_a_released_cube_as_deep_and_as_still_as_the_paper_scene(drops):
    """At 0.02 s MuJoCo's default contact (a time constant of 2 steps) rests a cube 0.83 mm deep, the paper scene's
    0.37 mm; the matched contact 0.41 mm, settled (no chatter), never rebounding, in the tray it was released above."""
    p, five, mat = drops["paper"], drops["five"], drops["matched"]
    assert abs(mat["rest"] - p["rest"]) < 1e-4, (mat["rest"], p["rest"])
    assert abs(five["rest"] - p["rest"]) > 3e-4  # the check can tell: MuJoCo's contact at 0.02 s sinks deeper
    for d in (p, mat):
        assert d["chatter"] < 1e-6 and d["rebound"] < 1e-4, d
        np.testing.assert_array_equal(d["xy"], (PAPER.tray_x[0], PAPER.tray_y))  # the same placement: that tray


def test_matched_contact_halves_the_landing_delay_left_at_five_substeps(drops):
    """From the heights the carry controllers release at, the paper scene's cubes pass the landing test 0.24 s
    after release on average, MuJoCo's contact at 0.02 s 0.43 s, the matched contact 0.34 s: half the 0.19 s
    bias is gone, 0.10 s (one control tick) is left (test_a_faster_recovery_at_0_02_s_launches_the_cube)."""
    p, five, mat = (drops[k]["delay"] for k in ("paper", "five", "matched"))
    assert five - p > 0.15, (five, p)
    assert 0.0 <= mat - p <= 0.12 and mat - p < 0.6 * (five - p), (mat, p, five)


def test_matched_rest_speed_reads_released_cubes_landed_in_the_paper_scenes_tick():
    """Issue 19: 5 x 0.02 s gave +0.37 decisions per task on the grid because placements read landed late (the
    landing test waits out the soft contact's slower recovery at 0.02 s): +1.0 tick on average with 0.01 m/s, from
    the carry heights, released at any phase of a tick (the reactive robot's 3.2 s grasp-and-place then overran its
    decision step). The matched scene's ``rest_speed`` reads them landed in the paper scene's tick on average; the
    paper scene and MuJoCo's contact keep 0.01 m/s."""
    from fabric_jax.sim.scene import MATCHED_CONTACT

    assert PAPER.rest_speed == SceneConfig().rest_speed == FIVE.rest_speed == 0.01
    assert MATCHED.rest_speed == MATCHED_CONTACT[0.02]["rest_speed"] > 0.01
    tick = PAPER.control_dt
    phases = (np.arange(10) + 0.5) / 10 * tick  # release times within a tick (s)
    mp, mm = _model(PAPER), _model(MATCHED)

    def shift(rest_speed):
        out = []
        for z in _CARRY_Z[::3]:
            lp = _drop(mp, PAPER, z, 1.0)[0] + 1
            lm = _drop(mm, MATCHED, z, 1.0, rest_speed)[0] + 1
            for tau in phases:
                tp = (np.ceil(tau / PAPER.timestep) + lp) * PAPER.timestep
                tm = (np.ceil(tau / MATCHED.timestep) + lm) * MATCHED.timestep
                out.append(np.ceil(tm / tick - 1e-9) - np.ceil(tp / tick - 1e-9))
        return float(np.mean(out))

    assert abs(shift(MATCHED.rest_speed)) < 0.2, shift(MATCHED.rest_speed)
    assert shift(0.01) > 0.8  # the check can tell: MuJoCo's rest speed reads them a tick late


@pytest.mark.parametrize("beta", [0.6, 0.8, 1.0])
def test_a_faster_recovery_at_0_02_s_launches_the_cube(beta):
    """Why the matched contact cannot land cubes as soon as the paper scene: a free-flight step of 0.02 s penetrates
    up to 31 mm at the impact speed (16 mm at 0.01 s); recovering that faster than the 0.01 s scene's rate per unit
    time (1 - beta = 0.755^2 per step, beta = 0.43) pushes the cube up faster than gravity can stop it, and the
    unilateral contact cannot pull it back: it leaves the table by more than the landing test's 4 mm."""
    dt, dd = FIVE.timestep, 0.957
    m = _model(FIVE, solref=(-beta * dd / dt ** 2, -1 / dt), solimp=(dd, dd, 0.001, 0.5, 2))
    _, zs, _ = _drop(m, FIVE, 0.12, 1.0)
    first = int(np.argmax(zs < 0))
    assert zs[first:].max() > _REST_Z, (beta, zs[first:].max())


def test_matched_contact_slides_and_throws_within_a_few_mm_of_the_paper_scene():
    """Throws and slides (the cube at belt speed, off the belt; releases in the simulator are from rest) end within
    2.5 mm of the paper scene's in x, y (MuJoCo's contact at 0.02 s: 2.4 mm) and 0.1 mm in height."""
    starts = [((0.5, -0.5, 0.3), (0.1, -0.2, 0.5)), ((0.0, 0.0, 0.025), (0.2, 0.0, 0.0)),
              ((0.3, 0.3, 0.075), (0.3, -0.1, 0.0))]
    models = {c: _model(c) for c in (PAPER, MATCHED)}
    for qpos, qvel in starts:
        end = {}
        for cfg, m in models.items():
            d = mujoco.MjData(m)
            d.qpos[:], d.qvel[:] = qpos, qvel
            for _ in range(int(round(1.5 / cfg.timestep))):
                mujoco.mj_step(m, d)
            end[cfg] = d.qpos.copy()
        diff = end[MATCHED] - end[PAPER]
        assert np.abs(diff[:2]).max() < 2.5e-3 and abs(diff[2]) < 1e-4, (qpos, diff)


def test_matched_contact_is_defined_for_its_timestep_only():
    from fabric_jax.sim.scene import SceneConfigError

    m = _model(MATCHED)
    assert m.pair_solref[0][0] < 0 and m.pair_solref[0][1] < 0  # direct stiffness and damping
    assert physics_mjcf(FIVE) == physics_mjcf(FIVE.replace(contact="mujoco"))  # the default writes no contact params
    with pytest.raises(SceneConfigError, match="'contact'.*0.02"):
        SceneConfig(contact="matched")
    with pytest.raises(SceneConfigError, match="'contact'"):
        SceneConfig(contact="stiff")
    from omegaconf import OmegaConf

    from pipelines.config import config_problems

    bad = config_problems(OmegaConf.create({"sim": {"physics_contact": "matched", "physics_substeps": 10}}))
    assert any("sim.physics_contact" in p and "physics_substeps=10" in p for p in bad), bad
    assert not config_problems(OmegaConf.create({"sim": {"physics_contact": "matched", "physics_substeps": 5}}))


def test_the_paper_experiment_takes_the_matched_scene_by_override():
    """``experiment=paper sim.physics_substeps=5 sim.physics_contact=matched``: the scene every MJX stage builds
    (``pipelines.common.scenario``) is MATCHED; without the overrides it stays the 10 x 0.01 s scene."""
    import os

    from hydra import compose, initialize_config_dir

    from pipelines import common

    conf = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        fast = compose(config_name="config", overrides=["experiment=paper", "sim.physics_substeps=5",
                                                         "sim.physics_contact=matched"])
        paper = compose(config_name="config", overrides=["experiment=paper"])
    assert common.scenario(fast, n_tasks=1).scene == MATCHED
    assert common.scenario(paper, n_tasks=1).scene == PAPER
