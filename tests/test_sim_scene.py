"""The conveyor scene in MJX, the action controllers and the subtask/task logic.

Physics is compiled once for the module: one jitted, vmapped scripted run over
a batch of 8 scenarios (rows below), 160 ticks of 0.1 s each.
"""

import json
import re
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.sim import physics as P
from fabric_jax.sim.scene import SceneConfig, SceneConfigError, build_mjcf, load_scene
from fabric_jax.sim.sensing import OBSERVABLES, true_observables
from fabric_jax.sim.tasks import (
    TaskConfig, TaskConfigError, default_task_config, load_task_config, task_config_from_dict)

T = 160
CFG = SceneConfig(belt_start=-0.4, belt_end=0.3, wait_time=2.0)
TASK = default_task_config().replace(global_success=1, global_fail=2)
OBS = {n: i for i, n in enumerate(OBSERVABLES)}

# scenario rows: (name, actor overrides, [(tick, human_cmd)], [(tick, robot_cmd)])
SCEN = [
    ("nobody", {}, [], []),
    ("human_grasp_early", dict(human_p_grasp=1.0, human_p_correct=1.0, human_hand_speed=0.6), [(0, P.H_GRASP)], []),
    ("human_fast", dict(human_p_grasp=1.0, human_p_correct=1.0, human_hand_speed=0.6), [(20, P.H_GRASP)], []),
    ("human_slow", dict(human_p_grasp=1.0, human_p_correct=1.0, human_hand_speed=0.3), [(20, P.H_GRASP)], []),
    ("robot_grasp", dict(robot_p_grasp=1.0, robot_p_correct=1.0), [], [(0, P.R_GRASP)]),
    ("wrong_tray", dict(human_p_grasp=1.0, human_p_correct=0.0), [(0, P.H_GRASP)], []),
    ("gestures", {}, [(5, P.H_WARN), (30, P.H_LOOK), (60, P.H_WALK)], []),
    ("grasp_fails", dict(human_p_grasp=0.0), [(0, P.H_GRASP)], []),
]
ROW = {name: i for i, (name, *_rest) in enumerate(SCEN)}


@pytest.fixture(scope="module")
def params():
    return load_scene(CFG, TASK)


@pytest.fixture(scope="module")
def runs(params):
    actors = [P.actor_params(**ov) for _, ov, _, _ in SCEN]
    actors = jax.tree.map(lambda *x: jnp.stack(x), *actors)
    h = np.full((len(SCEN), T), P.NO_CHANGE, np.int32)
    r = np.full((len(SCEN), T), P.NO_CHANGE, np.int32)
    for i, (_, _, hc, rc) in enumerate(SCEN):
        for t, c in hc:
            h[i, t] = c
        for t, c in rc:
            r[i, t] = c

    def run(key, a, hcmd, rcmd):
        s0 = P.env_reset(key, params, 0)

        def body(s, x):
            k, hh, rr = x
            s, ev = P.env_step(k, params, a, s, hh, rr)
            return s, (ev, true_observables(params, s), s.t, s.data.qpos, s.subtask, s.done)

        return jax.lax.scan(body, s0, (jax.random.split(key, T), hcmd, rcmd))

    keys = jax.random.split(jax.random.key(0), len(SCEN))
    final, (ev, obs, t, qpos, sub, done) = jax.jit(jax.vmap(run))(keys, actors, jnp.asarray(h), jnp.asarray(r))
    to_np = lambda x: jax.tree.map(np.asarray, x)
    return dict(final=final, ev=to_np(ev), obs=np.asarray(obs), t=np.asarray(t), qpos=np.asarray(qpos),
                sub=np.asarray(sub), done=np.asarray(done))


def first(mask):
    idx = np.flatnonzero(mask)
    assert idx.size, "event never happened"
    return int(idx[0])


# --- scene -------------------------------------------------------------------

def test_scene_loads_into_mjx_with_one_contact_pair(params):
    from mujoco import mjx
    import mujoco

    m = params.model
    assert isinstance(m, mjx.Model)
    # the physics model is the cube and the table alone (hand, head and effector are state, not bodies)
    assert params.npair == 1 and m.nq == 3 and m.nv == 3 and m.nmocap == 0 and m.nbody == 2
    mj = mujoco.MjModel.from_xml_string(build_mjcf(CFG))
    assert mj.nmocap == 3  # the rendered scene keeps them
    assert np.all(mj.geom_contype == 0) and np.all(mj.geom_conaffinity == 0), "only the explicit pair collides"
    d = mjx.make_data(m, impl="jax")
    assert P.contact_count(d) == 1


def test_importing_fabric_jax_does_not_import_mujoco():
    import subprocess, sys
    code = "import sys, fabric_jax, fabric_jax.sim.tasks; print('mujoco' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# --- belt, bin, terminal conditions ---------------------------------------------

def test_unpicked_cube_stops_at_sensor_then_runs_off_into_bin(runs):
    ev, obs, row = runs["ev"], runs["obs"], ROW["nobody"]
    arrive = first(ev.cube_arrived[row])
    # distance from start to stop sensor over belt speed, in 0.1 s ticks
    expect = (CFG.stop_x - CFG.cube_start[0]) / CFG.belt_speed
    assert abs(runs["t"][row, arrive] - expect) <= 0.1 + 1e-6
    fail = first(ev.subtask_fail[row])
    assert ev.to_bin[row, fail] and not ev.tray_update[row, fail]
    # waited at the sensor, then ran (belt_end - stop_x) to the bin
    dt_fail = runs["t"][row, fail] - runs["t"][row, arrive]
    run_off = (CFG.belt_end + CFG.cube_half - CFG.stop_x) / CFG.belt_speed
    assert abs(dt_fail - (CFG.wait_time + run_off)) <= 0.2
    assert obs[row, fail, OBS["subtask_fail"]] and not obs[row, fail, OBS["subtask_success"]]
    assert not obs[row, fail - 1, OBS["subtask_fail"]]


def test_task_fails_after_global_fail_bins_and_then_freezes(runs):
    ev, row = runs["ev"], ROW["nobody"]
    fails = np.flatnonzero(ev.subtask_fail[row])
    assert len(fails) == TASK.global_fail
    assert ev.task_fail[row, fails[-1]] and not ev.task_success[row].any()
    assert runs["obs"][row, fails[-1], OBS["task_fail"]]
    after = slice(fails[-1] + 1, None)
    assert runs["done"][row, after].all()
    assert np.ptp(runs["qpos"][row, after], axis=0).max() == 0.0, "frozen after the task ended"
    assert int(runs["final"].bin_load[row]) == TASK.global_fail


# --- grasps ---------------------------------------------------------------------

def test_human_grasp_puts_cube_in_rule_tray_and_tray_sensor_fires(runs, params):
    ev, obs, row = runs["ev"], runs["obs"], ROW["human_grasp_early"]
    g = first(ev.human_grasped[row])
    land = first(ev.tray_update[row])
    assert g < land
    correct = int(TASK.correct_trays()[0, 0])
    assert ev.outcome_tray[row, land] == correct and ev.placed_by[row, land] == P.HOLDER_HUMAN
    assert ev.subtask_success[row, land] and obs[row, land, OBS["subtask_success"]]
    assert ev.task_success[row, land] and obs[row, land, OBS["task_success"]]  # global_success = 1
    assert int(runs["final"].tray_load[row, correct]) == 1
    assert int(runs["final"].n_success_human[row]) == 1
    # while carrying, the grasp attempt observable is on
    assert obs[row, g + 1, OBS["grasp_attempt"]]


def test_slower_type_takes_longer_for_the_same_grasp(runs):
    ev = runs["ev"]
    start = 20  # both commanded at tick 20, after the cube stopped at the sensor
    assert first(ev.cube_arrived[ROW["human_fast"]]) < start
    hand = np.array(CFG.hand_rest, np.float64)
    grip = np.array([CFG.stop_x, 0.0, 2 * CFG.cube_half])
    tray = int(TASK.correct_trays()[0, 0])
    drop = np.array([CFG.tray_x[tray], CFG.tray_y, CFG.carry_height + 2 * CFG.cube_half])
    dist = np.linalg.norm(grip - hand) + np.linalg.norm(drop - grip)
    durs = {}
    for name, speed in (("human_fast", 0.6), ("human_slow", 0.3)):
        row = ROW[name]
        done = first(ev.human_done[row, start:]) + start
        assert ev.human_grasped[row, start:done + 1].any()
        dur = (done + 1 - start) * CFG.control_dt
        assert abs(dur - dist / speed) <= CFG.control_dt + 0.02, (name, dur, dist / speed)
        durs[name] = dur
    assert durs["human_slow"] > 1.8 * durs["human_fast"]


def test_robot_grasp_places_cube_and_counts_for_the_robot(runs):
    ev, row = runs["ev"], ROW["robot_grasp"]
    land = first(ev.tray_update[row])
    assert ev.robot_grasped[row, :land + 1].any()
    assert ev.placed_by[row, land] == P.HOLDER_ROBOT and ev.subtask_success[row, land]
    assert int(runs["final"].n_success_robot[row]) == 1 and int(runs["final"].n_success_human[row]) == 0


def test_wrong_tray_is_a_sensed_subtask_fail(runs):
    ev, row = runs["ev"], ROW["wrong_tray"]
    land = first(ev.tray_update[row])
    assert ev.outcome_tray[row, land] != int(TASK.correct_trays()[0, 0])
    assert ev.subtask_fail[row, land] and not ev.subtask_success[row, land]
    assert runs["obs"][row, land, OBS["subtask_fail"]]


def test_failed_grasp_leaves_cube_to_run_off(runs):
    ev, row = runs["ev"], ROW["grasp_fails"]
    f = first(ev.human_grasp_failed[row])
    assert ev.human_done[row, f] and not ev.human_grasped[row].any()
    b = first(ev.to_bin[row])
    assert b > f


def test_gestures_are_sensed_from_the_bodies(runs):
    obs, row = runs["obs"], ROW["gestures"]
    assert obs[row, 0:5, OBS["human_detected"]].all()
    assert obs[row, 20:30, OBS["warning"]].all()  # hand raised 0.4 m at 0.5 m/s: up by tick ~14
    assert not obs[row, 20:30, OBS["idle"]].any()
    assert obs[row, 35:45, OBS["looking_around"]].any()
    assert not obs[row, 100:, OBS["human_detected"]].any()  # walked away
    ev = runs["ev"]
    assert ev.human_done[row, 5:30].any() and ev.human_done[row, 30:60].any() and ev.human_done[row, 60:].any()


def test_no_nan_in_the_trajectory(runs):
    assert np.isfinite(runs["qpos"]).all() and np.isfinite(runs["t"]).all()


# --- config validation (no physics) ------------------------------------------

def test_transcribed_rules_match_the_reference_config(reference_dir):
    ref = load_task_config(reference_dir / "configs" / "IE_task_config.json")
    default = default_task_config()
    assert ref.rules == default.rules and ref.colour_order == default.colour_order
    assert (ref.global_success, ref.global_fail, ref.same_action_timeout, ref.n_subtasks) == (7, 3, 3.0, 10)
    assert ref.task_names == default.task_names


@pytest.mark.parametrize("change, field", [
    (dict(same_action_timeout=-1.0), "same_action_timeout"),
    (dict(decision_latency=-0.1), "decision_latency"),
    (dict(global_success=11), "global_success"),
    (dict(colour_order=(0, 1, 2, 0, 2, 1, 0, 1, 2, 5)), "colour_order[9]"),
    (dict(n_subtasks=0), "n_subtasks"),
])
def test_task_config_errors_name_the_field(change, field):
    with pytest.raises(TaskConfigError, match=re.escape(field)):
        TaskConfig(**change)


def test_json_rules_naming_unknown_colour_or_tray_fail_with_path(reference_dir, tmp_path):
    data = json.loads((reference_dir / "configs" / "IE_task_config.json").read_text())
    bad = json.loads(json.dumps(data))
    bad["config"]["purple_subtasks_order"] = ["1"]
    with pytest.raises(TaskConfigError, match="config.purple_subtasks_order.*unknown colour"):
        task_config_from_dict(bad, source="x.json")
    bad = json.loads(json.dumps(data))
    bad["task"]["3"]["subtask"]["4"]["object_4"] = {"tray": "1"}
    with pytest.raises(TaskConfigError, match=r"task\.3\.subtask\.4\.object_4"):
        task_config_from_dict(bad, source="x.json")
    bad = json.loads(json.dumps(data))
    bad["config"]["same_action_timeout"] = "-3"
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(bad))
    with pytest.raises(TaskConfigError, match=r"bad\.json.*same_action_timeout"):
        load_task_config(p)


@pytest.mark.parametrize("change, field", [
    (dict(wait_time=-1.0), "wait_time"),
    (dict(belt_speed=0.0), "belt_speed"),
    (dict(stop_x=2.0), "stop_x"),
    (dict(tray_x=(0.0, 0.1)), "tray_x"),
    (dict(timestep=float("nan")), "timestep"),
    (dict(solver="PGS"), "solver"),
])
def test_scene_config_errors_name_the_field(change, field):
    with pytest.raises(SceneConfigError, match=re.escape(field)):
        SceneConfig(**change)


def test_tray_count_mismatch_fails_before_compiling():
    with pytest.raises(SceneConfigError, match="tray_x"):
        load_scene(SceneConfig(tray_x=(-0.3, 0.3)), default_task_config())


def test_actor_params_errors_name_the_field():
    with pytest.raises(P.ActorParamsError, match="human_p_correct"):
        P.actor_params(human_p_correct=1.5)
    with pytest.raises(P.ActorParamsError, match="robot_speed"):
        P.actor_params(robot_speed=-0.1)
    with pytest.raises(P.ActorParamsError, match="batch shapes"):
        P.actor_params(human_hand_speed=np.ones(3), robot_speed=np.ones(4))


def test_traits_map_to_skills_monotonically():
    a = P.actor_params_from_traits(np.array([0.0, 1.0, 1.0]), np.array([1.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    hs, pc = np.asarray(a.human_hand_speed), np.asarray(a.human_p_correct)
    assert hs[1] > hs[0] and pc[1] > pc[0]  # expertise
    assert hs[2] < hs[1] and pc[2] < pc[1]  # fatigue of a low-stamina human
    assert np.all(np.asarray(a.robot_p_correct) >= 0.95)
