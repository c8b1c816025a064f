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
    """The paper run's physics (``sim.physics_solver=CG``, ``sim.physics_substeps=5``: 5 steps of 0.02 s per
    0.1 s control tick) against the default (Newton, 10 x 0.01 s) on a cube released from rest above a tray
    (how both actors place). At 0.02 s MuJoCo softens the contact (its time constant is kept >= 2 steps), so
    the cube sinks deeper on impact and comes to rest later: at most 2 control ticks (0.2 s), within 1 mm of
    the same place; CG alone changes nothing here (test_cg_solver_lands_and_slides_the_cube_like_newton)."""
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
