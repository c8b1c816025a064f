"""The MJX backend of the rollout: same outputs as the event backend, physics-driven durations and
outcomes, reproducible, no NaN; the event backend calibrated from MJX runs matches them.

One MJX rollout is compiled for the module (24 pairs x 1 task x 40 decision steps on a short
belt); the event-backend comparison run (calibrated from it) is compiled once too.
"""

import dataclasses

import jax
import numpy as np
import pytest

from fabric_jax.humans.model import known_types
from fabric_jax.sim import controllers as ctl
from fabric_jax.sim.event import calibrate, calibration_table
from fabric_jax.sim.params import as_env_params
from fabric_jax.sim.mjx_backend import BODIES, step_ticks
from fabric_jax.sim.rollout import Scenario, ScenarioError, StepLog, TaskLog, rollout, rollout_pairs
from fabric_jax.sim.scene import SceneConfig
from tests.cheap_policy import controller_library

SCENE = SceneConfig(belt_start=-0.4, belt_end=0.3, wait_time=4.0)
SC = Scenario(n_tasks=1, max_steps=40, backend="mjx", scene=SCENE)
TYPES = np.array([0, 3, 5, 6, 9, 10, 12, 15], np.int32)
PID = np.repeat(np.arange(3, dtype=np.int32), len(TYPES))
TID = np.tile(TYPES, 3)
# tolerances of the event-vs-MJX comparison (see test_calibrated_event_backend_matches_mjx)
LOG_MEDIAN_TOL = 0.25  # |log(median_event / median_mjx)| per human action
RATE_TOL = 0.12  # absolute difference of the right-tray rates and of the subtask outcome fractions
WAIT_TOL_S = 1.0  # s, median time from a subtask's start to its cube running off (a third of a step)


@pytest.fixture(scope="module")
def library():
    return controller_library()


@pytest.fixture(scope="module")
def mjx_run(library):
    return rollout_pairs(jax.random.key(0), library, known_types().traits, PID, TID, SC)


def _np(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def test_same_log_structure_as_event_backend(mjx_run):
    steps, tasks = mjx_run
    assert isinstance(steps, StepLog) and isinstance(tasks, TaskLog)
    n = len(PID)
    assert steps.obs.shape == (n, 1, SC.max_steps, 9)
    assert steps.belief.shape[:3] == (n, 1, SC.max_steps)
    assert steps.poses.shape == (n, 1, SC.max_steps, len(BODIES), 7)
    assert tasks.utility.shape == (n, 1)
    np.testing.assert_array_equal(np.asarray(tasks.policy_id)[:, 0], PID)
    np.testing.assert_array_equal(np.asarray(tasks.type_id)[:, 0], TID)


def test_no_nan_and_consistent_metrics(mjx_run):
    steps, tasks = _np(mjx_run)
    for leaf in jax.tree_util.tree_leaves((steps, tasks)):
        if np.issubdtype(leaf.dtype, np.floating):
            assert np.all(np.isfinite(leaf))
    np.testing.assert_allclose(tasks.utility, (steps.reward * SC.gamma ** np.arange(SC.max_steps)).sum(-1),
                               rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(tasks.duration, (steps.duration * steps.valid).sum(-1), rtol=1e-5)
    # every ended subtask is one success or one fail; the counts agree with the task table
    succ, fail = steps.obs[..., 7] & steps.valid, steps.obs[..., 8] & steps.valid
    assert not np.any(succ & fail)
    np.testing.assert_array_equal((succ | fail).sum(-1), tasks.n_subtasks)
    assert np.all(tasks.n_subtasks >= 1)  # the physics ran cubes to an outcome in every pair
    # the no-robot entries never place a cube
    assert not np.any(steps.placed_by[PID == ctl.NONE] == 2)


def test_durations_come_from_ticks_and_triggers(mjx_run):
    steps, _ = _np(mjx_run)
    v = steps.valid
    dur = steps.duration[v]
    dt = SCENE.control_dt
    n_to, n_lat = step_ticks(SC)
    np.testing.assert_allclose(dur / dt, np.round(dur / dt), atol=1e-3)  # whole control ticks
    assert dur.min() >= dt and dur.max() <= (n_to + n_lat) * dt + 1e-5
    # interrupts and action ends make many steps shorter than the timeout, idle runs to it
    assert np.mean(dur < SC.task_config.same_action_timeout) > 0.3
    idle = (steps.human_action == 2) & v & ~steps.obs[..., 7] & ~steps.obs[..., 8]
    assert np.median(steps.duration[idle]) == pytest.approx((n_to + n_lat) * dt, abs=1e-5)
    # a subtask outcome ends the step at once: the decision follows within the latency
    ended = (steps.obs[..., 7] | steps.obs[..., 8]) & v
    assert np.mean(steps.duration[ended] < SC.task_config.same_action_timeout) > 0.5


def test_poses_follow_the_scene(mjx_run):
    steps, _ = _np(mjx_run)
    poses = steps.poses[steps.valid]
    q = poses[..., 3:]
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-4)  # unit quaternions
    cube_z = poses[:, 0, 2]
    assert cube_z.min() > -1e-3  # the cube never sinks through the table
    hand = poses[:, 1, :3]
    assert np.any(hand[:, 1] < SCENE.workspace_y[0])  # some humans walked away ...
    away = steps.obs[..., 0][steps.valid] == 0
    np.testing.assert_array_equal(away, (hand[:, 1] < SCENE.workspace_y[0]) | (hand[:, 1] > SCENE.workspace_y[1])
                                  | (hand[:, 0] < SCENE.workspace_x[0]) | (hand[:, 0] > SCENE.workspace_x[1]))


def test_reproducible_per_key(library, mjx_run):
    again = rollout_pairs(jax.random.key(0), library, known_types().traits, PID, TID, SC)
    np.testing.assert_array_equal(np.asarray(again[0].code9), np.asarray(mjx_run[0].code9))
    np.testing.assert_array_equal(np.asarray(again[0].poses), np.asarray(mjx_run[0].poses))
    other = rollout_pairs(jax.random.key(1), library, known_types().traits, PID, TID, SC)
    assert not np.array_equal(np.asarray(other[0].code9), np.asarray(mjx_run[0].code9))


@pytest.fixture(scope="module")
def calibrated_event_run(library, mjx_run):
    """event.calibrate on the MJX steps (in the world the MJX run used: its hand-speed law and
    fatigue slowdown), then the event backend on the same pairs, 8 seeds each.
    Returns (MJX calibration table, fitted EventParams, event calibration table)."""
    mjx_tab = calibration_table(*mjx_run)
    world = as_env_params(SC)
    params = calibrate(mjx_tab, base=world.event, fatigue_slowdown=float(world.fatigue_slowdown))
    rep = 8
    ev_sc = dataclasses.replace(SC, backend="event", log_poses=False)
    ev_run = rollout_pairs(jax.random.key(5), library, known_types().traits, np.tile(PID, rep), np.tile(TID, rep),
                           ev_sc, event_params=params)
    return mjx_tab, params, calibration_table(*ev_run)


def test_calibrated_event_backend_matches_mjx(calibrated_event_run):
    """Per-action median durations within LOG_MEDIAN_TOL in log space, right-tray rates within RATE_TOL."""
    mjx_tab, params, ev_tab = calibrated_event_run
    # SC's world is the default one: calibrate's defaults fit in it too (not in default_event_params')
    np.testing.assert_allclose(calibrate(mjx_tab).log_median, params.log_median, rtol=1e-6)
    compared = 0
    for a in range(5):
        d_m = mjx_tab.action_duration[(mjx_tab.human_action == a) & (mjx_tab.action_duration > 0)]
        d_e = ev_tab.action_duration[(ev_tab.human_action == a) & (ev_tab.action_duration > 0)]
        if len(d_m) < 15:
            continue
        compared += 1
        assert len(d_e) > 0, f"action {a}: the calibrated event backend never completes it"
        gap = abs(np.log(np.median(d_e) / np.median(d_m)))
        assert gap < LOG_MEDIAN_TOL, f"action {a}: median {np.median(d_e):.3f} s (event) vs {np.median(d_m):.3f} s (mjx)"
    assert compared >= 2
    for who in ("human", "robot"):
        m = mjx_tab[mjx_tab[f"{who}_placed"]]
        e = ev_tab[ev_tab[f"{who}_placed"]]
        if len(m) < 10:
            continue
        assert abs(e[f"{who}_correct"].mean() - m[f"{who}_correct"].mean()) < RATE_TOL, who


def test_calibrated_event_backend_matches_mjx_belt_wait_and_outcomes(calibrated_event_run):
    """The belt wait fitted from MJX run-offs (cubes nobody placed or gave up on) reproduces MJX's time
    to run-off within WAIT_TOL_S, where the world's uncalibrated wait (which leaves out the belt's
    transport) does not; the fractions of subtasks that end in success / a wrong placement / a run-off
    agree within RATE_TOL."""
    mjx_tab, params, ev_tab = calibrated_event_run
    t_off = {}
    for name, tab in (("mjx", mjx_tab), ("event", ev_tab)):
        off = tab[(tab.outcome == 3) & ~tab.gave_up]
        assert len(off) >= 5, f"{name}: only {len(off)} untouched run-offs"
        t_off[name] = float(np.median(off.subtask_time))
    assert abs(t_off["event"] - t_off["mjx"]) < WAIT_TOL_S, t_off
    world_wait = float(as_env_params(SC).event.wait_time)
    assert float(params.wait_time) != pytest.approx(world_wait)
    # the uncalibrated wait would notice run-offs about half a step after it: too early by > WAIT_TOL_S
    half_step = 0.5 * float(np.median(ev_tab.duration))
    assert abs(world_wait + half_step - t_off["mjx"]) > WAIT_TOL_S
    for c, what in ((1, "success"), (2, "wrong placement"), (3, "run-off")):
        r_m = np.mean(mjx_tab.outcome[mjx_tab.outcome > 0] == c)
        r_e = np.mean(ev_tab.outcome[ev_tab.outcome > 0] == c)
        assert abs(r_e - r_m) < RATE_TOL, f"{what}: {r_e:.3f} of subtasks (event) vs {r_m:.3f} (mjx)"


@pytest.mark.parametrize("kw, field", [
    (dict(scene=SceneConfig(tray_x=(-0.3, 0.3))), "scene.tray_x"),
    (dict(task_config=Scenario().task_config.replace(same_action_timeout=0.05)), "task_config.same_action_timeout"),
    (dict(scene="default"), "scene"),
])
def test_bad_mjx_scenarios_name_the_field(kw, field):
    with pytest.raises(ScenarioError, match=rf"field '{field}'"):
        Scenario(backend="mjx", **kw)


def test_bad_scene_config_fails_before_compiling():
    from fabric_jax.sim.scene import SceneConfigError

    with pytest.raises(SceneConfigError, match="field 'wait_time'"):
        Scenario(backend="mjx", scene=SceneConfig(wait_time=-1.0))


def test_mcap_recording_with_body_poses_round_trips(mjx_run, tmp_path):
    from fabric_jax.abps.tables import step_table
    from fabric_jax.sim.recording import read_recording, record_rollout

    steps, _ = mjx_run
    ids = dict(policy_id=PID, type_id=TID)
    path = record_rollout(tmp_path / "mjx.mcap", steps, pairs=[0, 13], ids=ids)
    got = read_recording(path, poses=True)
    want = step_table(steps, ids)
    want = want[want.pair.isin([0, 13])].reset_index(drop=True)
    import pandas as pd

    pd.testing.assert_frame_equal(got[want.columns.tolist()], want)
    poses = np.asarray(steps.poses)[0, 0][np.asarray(steps.valid)[0, 0]]
    g0 = got[got.pair == 0]
    np.testing.assert_allclose(g0[["pose_cube_x", "pose_cube_y", "pose_cube_z"]].to_numpy(), poses[:, 0, :3], atol=1e-6)
    np.testing.assert_allclose(g0[["pose_head_qw", "pose_head_qz"]].to_numpy(), poses[:, 2, [3, 6]], atol=1e-6)


def test_tasks_side_by_side_equal_the_sequential_rollout(library):
    """rollout_pairs_parallel (every task at once, rounds until every pair's chain of histories n_r
    is settled) gives exactly rollout_pairs' logs; the robot's grasps change later tasks'
    histories, so it needs more than one round, and fewer than n_tasks. Event backend (no MJX
    compile)."""
    from fabric_jax.sim.mjx_backend import rollout_pairs_parallel

    sc = Scenario(n_tasks=5, max_steps=16, log_steps=False)
    pid, tid = np.repeat(np.arange(3, dtype=np.int32), 4), np.tile(np.array([0, 5, 10, 15], np.int32), 3)
    seq_steps, seq_tasks = _np(rollout_pairs(jax.random.key(3), library, known_types().traits, pid, tid, sc))
    steps, tasks, info = rollout_pairs_parallel(jax.random.key(3), library, known_types().traits, pid, tid, sc,
                                                small_fraction=1.0, guess="none")
    assert 2 <= info["rounds"] < sc.n_tasks
    assert info["tasks_run"][0] == len(pid) * sc.n_tasks and info["converged"]
    assert all(0 < n <= w for n, w in zip(info["tasks_run"], info["widths"]))
    for f in ("utility", "task_success", "n_steps", "warnings", "n_subtasks", "policy_id", "type_id"):
        np.testing.assert_array_equal(getattr(tasks, f), getattr(seq_tasks, f), err_msg=f)
    for f in ("valid", "code6", "code9", "robot_action"):
        np.testing.assert_array_equal(getattr(steps, f), getattr(seq_steps, f), err_msg=f)
    # the histories matter: the same tasks run from a fresh human's history (one round) differ
    _, fresh, _ = rollout_pairs_parallel(jax.random.key(3), library, known_types().traits, pid, tid, sc,
                                         small_fraction=1.0, max_rounds=1, check_fixed_point=False, guess="none")
    assert not np.array_equal(fresh.utility, seq_tasks.utility)
    # another first guess changes the rounds, never the result
    _, robot_guess, info_r = rollout_pairs_parallel(jax.random.key(3), library, known_types().traits, pid, tid, sc,
                                                    small_fraction=1.0, guess="robot")
    np.testing.assert_array_equal(robot_guess.utility, seq_tasks.utility)
    assert info_r["converged"] and info_r["rounds"] <= sc.n_tasks


def test_rollout_side_by_side_gives_the_same_logs(library):
    """rollout(side_by_side=True) (the humans stage's MJX behaviour runs) returns rollout's logs and ids."""
    sc = Scenario(n_tasks=3, max_steps=12)
    traits = known_types().traits[:3]
    s0, t0, ids0 = rollout(jax.random.key(5), library, traits, sc, n_seeds=2)
    s1, t1, ids1 = rollout(jax.random.key(5), library, traits, sc, n_seeds=2, side_by_side=True)
    for a, b in zip(ids0, ids1):
        np.testing.assert_array_equal(a, b)
    for f in ("utility", "task_success", "n_steps"):
        np.testing.assert_array_equal(np.asarray(getattr(t0, f)), getattr(t1, f), err_msg=f)
    for f in ("valid", "code6", "human_action", "robot_action"):
        np.testing.assert_array_equal(np.asarray(getattr(s0, f)), getattr(s1, f), err_msg=f)


def test_bounded_rounds_keep_every_settled_task_exact(library):
    """rollout_pairs_parallel(max_rounds=N, check_fixed_point=False): the tasks whose chain of histories
    settled within N rounds have exactly the sequential logs; the others keep their run at the history the
    last round implied (so at least the settled tasks, and usually more, agree). Event backend."""
    from fabric_jax.sim.mjx_backend import rollout_pairs_parallel

    sc = Scenario(n_tasks=5, max_steps=16, log_steps=False)
    pid, tid = np.repeat(np.arange(3, dtype=np.int32), 4), np.tile(np.array([0, 5, 10, 15], np.int32), 3)
    _, exact, info_x = rollout_pairs_parallel(jax.random.key(3), library, known_types().traits, pid, tid, sc,
                                              small_fraction=1.0, guess="none")
    assert info_x["rounds"] >= 2  # the bound below cuts real rounds
    _, bounded, info = rollout_pairs_parallel(jax.random.key(3), library, known_types().traits, pid, tid, sc,
                                              small_fraction=1.0, guess="none", max_rounds=1,
                                              check_fixed_point=False)
    assert info["rounds"] == 1 and not info["converged"]
    n_settled = info["settled"][-1]
    assert 0 < n_settled < len(pid) * sc.n_tasks
    same = np.asarray(bounded.utility) == np.asarray(exact.utility)
    assert same.sum() >= n_settled
    assert same[:, 0].all()  # every pair's first task starts from a fresh history: always settled
    with pytest.raises(RuntimeError, match="not settled after 1 rounds"):
        rollout_pairs_parallel(jax.random.key(3), library, known_types().traits, pid, tid, sc, small_fraction=1.0,
                               guess="none", max_rounds=1)


def test_two_rounds_give_the_exact_runs_models_within_sampling_error(library):
    """abps.mjx_rounds=2 (the paper run's): stopped after 2 rounds, the per-(policy, type) utility means
    differ from the fixed point's by well under one standard error in every cell (the few unsettled tasks
    run at nearly their history), while stopping after 1 round (every later task at the guessed history)
    shifts some cell by more than that. Event backend, 3 x 16 x 40 (the fixed point needs 3 rounds)."""
    from fabric_jax.sim.mjx_backend import rollout_pairs_parallel

    n_p, n_t, n = 3, 16, 40
    sc = Scenario(n_tasks=n, max_steps=32, log_steps=False, task_ids=tuple(range(29)))
    pid, tid = np.repeat(np.arange(n_p, dtype=np.int32), n_t), np.tile(np.arange(n_t, dtype=np.int32), n_p)

    def run(**kw):
        _, tasks, info = rollout_pairs_parallel(jax.random.key(0), library, known_types().traits, pid, tid, sc, **kw)
        return np.asarray(tasks.utility, np.float64).reshape(n_p, n_t, n), info

    exact, info = run()
    assert info["rounds"] == 3 and info["converged"]
    se = exact.std(-1, ddof=1) / np.sqrt(n)
    z = {r: np.abs(run(max_rounds=r, check_fixed_point=False)[0].mean(-1) - exact.mean(-1)) / np.maximum(se, 1e-9)
         for r in (1, 2)}
    assert z[2].max() < 0.5, z[2].max()
    assert z[1].max() > 0.5, z[1].max()  # one round is not enough: the check can tell


def test_calibrate_fits_durations_truncated_at_the_timeout():
    """Both backends record an action's duration only when it ends before the same-action timeout:
    calibrate recovers a log-normal's median and spread from such truncated records (their plain
    median and MAD, which the event backend would truncate again, are too short and too narrow)."""
    import pandas as pd

    world = as_env_params(SC)
    timeout = float(world.same_action_timeout)
    rng = np.random.default_rng(0)
    n, mu, sigma = 4000, 0.3, 0.8
    expertise, fatigue = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    ev = world.event
    speed = float(ev.hand_speed_lo) + (float(ev.hand_speed_hi) - float(ev.hand_speed_lo)) * expertise
    e = float(ev.speed_exponent[0])
    shift = e * np.log(float(ev.ref_speed) / speed) + e * np.log1p(float(world.fatigue_slowdown) * fatigue)
    d = np.exp(mu + shift + sigma * rng.standard_normal(n))
    keep = d < timeout
    tab = pd.DataFrame({"human_action": 0, "action_duration": d[keep], "expertise": expertise[keep], "fatigue": fatigue[keep]})
    p = calibrate(tab, base=ev, fatigue_slowdown=float(world.fatigue_slowdown), timeout=timeout)
    assert abs(float(p.log_median[0]) - mu) < 0.08 and abs(float(p.log_sigma[0]) - sigma) < 0.08
    naive = np.median(np.log(d[keep]) - shift[keep])  # the untruncated fit's median is well below the truth
    assert mu - naive > 0.1
