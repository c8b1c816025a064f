"""EnvParams as traced data (one jitted call over a batch of settings), the two study settings,
the original's sensing (co-occurring observables, the 6-bit code) and traits of file-loaded types."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.humans.model import known_types, load_reference_type, make_params, traits_from_name
from fabric_jax.models import observations as obsmod
from fabric_jax.sim import controllers as ctl
from fabric_jax.sim import study as st
from fabric_jax.sim.params import (EnvParamsError, default_env_params, env_params_from_dict, load_env_params,
                                   save_env_params, stack_env_params)
from fabric_jax.sim.rollout import Scenario, rollout_pairs, sense_flip, task_traits
from tests.cheap_policy import controller_library

SC = Scenario(n_tasks=2, max_steps=24, log_steps=False)
TYPES = np.array([0, 6, 9, 15], np.int32)


@pytest.fixture(scope="module")
def library():
    return controller_library()


def test_a_batch_of_settings_runs_in_one_call_and_matches_single_rollouts(library):
    """run_study's vmapped settings give exactly what rollout_pairs gives for each setting alone."""
    base = default_env_params(SC)
    settings = [base, base.replace(event_wait_time=jnp.float32(2.0), gamma=jnp.float32(0.9))]
    batch = stack_env_params(settings)
    pid = np.repeat(np.arange(3, dtype=np.int32), len(TYPES))
    tid = np.tile(TYPES, 3)
    key = jax.random.key(3)
    summ = st.run_study(key, library, known_types().traits, SC, batch, policy_ids=pid, type_ids=tid, common_keys=False)
    assert summ.code6_counts.shape == (2, len(pid), 64) and summ.utility.shape == (2, len(pid), SC.n_tasks)
    for i, p in enumerate(settings):
        # rollout_pairs splits its key the same way: pass the parent key
        steps, tasks = rollout_pairs(key, library, known_types().traits, pid, tid, SC, env_params=p)
        np.testing.assert_allclose(summ.utility[i], np.asarray(tasks.utility), rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(summ.n_steps[i], np.asarray(steps.valid).sum((1, 2)))
    # the settings are different worlds: a 2 s belt wait loses cubes the 10 s wait does not
    assert summ.success_rate[1].mean() < summ.success_rate[0].mean() - 0.05


def test_common_keys_pair_the_policies_of_a_type_and_seed():
    """run_study's default draws a (type, seed)'s numbers alike under every policy: two copies of one policy give
    the same cells; with independent keys per pair they do not."""
    twins = controller_library(kinds=(ctl.APOMDP, ctl.APOMDP))
    env = default_env_params(SC)
    paired = st.run_study(jax.random.key(5), twins, known_types().traits, SC, env, n_seeds=2)
    u = paired.utility[0].reshape(2, 16, 2, SC.n_tasks)  # (policy, type, seed, task)
    np.testing.assert_array_equal(u[0], u[1])
    assert not np.array_equal(u[:, :, 0], u[:, :, 1])  # the seeds differ
    apart = st.run_study(jax.random.key(5), twins, known_types().traits, SC, env, n_seeds=2, common_keys=False)
    v = apart.utility[0].reshape(2, 16, 2, SC.n_tasks)
    assert not np.array_equal(v[0], v[1])


def test_env_params_round_trip_and_bad_values_name_the_field(tmp_path):
    p = default_env_params(SC).replace(p_miss=jnp.asarray([0.0, 0.1, 0.2, 0.0, 0.05], jnp.float32))
    path = save_env_params(p, tmp_path / "p.json", meta={"by": "test"})
    q = load_env_params(path)
    np.testing.assert_allclose(np.asarray(q.p_miss), np.asarray(p.p_miss))
    np.testing.assert_allclose(np.asarray(q.event.log_median), np.asarray(p.event.log_median))
    with pytest.raises(EnvParamsError, match="p_false"):
        env_params_from_dict({"p_false": [0.0, 0.0, 1.5, 0.0, 0.0]})
    with pytest.raises(EnvParamsError, match="event.wait_time"):
        env_params_from_dict({"event": {"wait_time": -1.0}})
    with pytest.raises(EnvParamsError, match="bogus"):
        env_params_from_dict({"bogus": 1.0})
    with pytest.raises(EnvParamsError, match="p_miss"):
        env_params_from_dict({"p_miss": [0.1, 0.1]})


def test_sensing_keeps_co_occurring_observables_and_flips_each_one():
    """detected + looking + idle survive together without noise; flips follow p_miss/p_false."""
    true5 = jnp.asarray([True, True, False, False, True])
    z = jnp.zeros(5)
    out = sense_flip(jax.random.key(0), true5, z, z)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(true5))
    keys = jax.random.split(jax.random.key(1), 4000)
    miss = jnp.asarray([0.0, 0.3, 0.0, 0.0, 0.0])
    false = jnp.asarray([0.0, 0.0, 0.0, 0.2, 0.0])
    outs = np.asarray(jax.vmap(lambda k: sense_flip(k, true5, miss, false))(keys))
    assert abs(outs[:, 1].mean() - 0.7) < 0.03 and abs(outs[:, 3].mean() - 0.2) < 0.03
    assert outs[:, 0].all() and outs[:, 4].all() and not outs[:, 2].any()
    # an undetected human's gestures are not reported
    hidden = jax.vmap(lambda k: sense_flip(k, jnp.asarray([False, False, True, True, True]), z, jnp.full(5, 0.5)))(keys)
    hidden = np.asarray(hidden)
    assert not hidden[~hidden[:, 0]][:, 2:].any()


def test_code6_follows_the_reference_bit_order():
    """bit i: detected, looking around, grasped successfully, grasp failed, warning, idle."""
    obs = np.zeros((4, 9), bool)
    obs[0, [0, 1, 4]] = True  # look around: detected + looking + idle
    obs[1, [0, 2]] = True  # grasp
    obs[2, [0, 2]] = True  # grasp that failed
    obs[3, [0, 3]] = True  # warning
    codes = obsmod.abps_code6_sensed(obs, np.array([False, False, True, False]))
    np.testing.assert_array_equal(codes, [1 + 2 + 32, 1 + 4, 1 + 8, 1 + 16])


def test_simulation_setting_is_one_package_per_task_with_the_packaged_files():
    pol, typ = st.simulation_files()
    assert [p.stem for p in pol] == list(st.SIM_POLICIES) and [t.stem for t in typ] == list(st.SIM_TYPES)
    sc = st.simulation_scenario(n_tasks=1)
    assert sc.task_config.n_subtasks == 1 and sc.task_config.global_success == 1 and sc.obs_model == "simulation"
    us = st.user_study_scenario(n_tasks=1)
    assert us.task_config.n_subtasks == 10 and us.task_config.global_success == 7 and us.obs_model == "user_study"


def test_file_loaded_types_keep_their_traits(library):
    """A POMDPX type's name gives its traits; expertise and stamina then drive its skills."""
    np.testing.assert_array_equal(traits_from_name("expert_tired_noncollaborative"), [1.0, 0.0, 0.5, 0.0])
    np.testing.assert_array_equal(traits_from_name("distracted_collaborative"), [0.5, 0.5, 0.0, 1.0])
    np.testing.assert_array_equal(traits_from_name("default"), [-1.0] * 4)
    _, typ = st.simulation_files()
    by = {t.stem: t for t in typ}
    exp = make_params(load_reference_type(by["expert_nontired_collaborative"]))
    beg = make_params(load_reference_type(by["beginner_tired_collaborative"]))
    e_x, f_x = (float(v) for v in task_traits(exp))
    e_b, f_b = (float(v) for v in task_traits(beg))
    assert e_x == 1.0 and f_x == 0.0 and e_b == 0.0 and f_b == 1.0


def test_simulation_study_runs_on_the_mjx_backend_with_one_storage_tray(library):
    """One package per task under physics: each task ends after one package (or at the step cap)."""
    from fabric_jax.sim.scene import SceneConfig

    sc = st.simulation_scenario(n_tasks=1, max_steps=6, backend="mjx",
                                scene=SceneConfig(tray_x=(0.0,), belt_start=-0.4, belt_end=0.3, wait_time=4.0))
    pid = np.array([0, 1], np.int32)
    tid = np.array([15, 0], np.int32)
    steps, tasks = rollout_pairs(jax.random.key(2), library, known_types().traits, pid, tid, sc)  # key 2: a grasp
    assert np.all(np.asarray(tasks.n_subtasks) <= 1)  # that does not store the package
    valid = np.asarray(steps.valid)
    codes = np.asarray(steps.code6)[valid]
    assert valid.sum() > 0 and codes.min() >= 0 and codes.max() < 64
    assert np.all(np.isfinite(np.asarray(tasks.utility)))
    # the sampler's R1 in MJX too: a grasp that does not store the package never reads "grasped successfully"
    # (MJX's grip already fails unless the human is in GlobalSuccess; R1 covers a grasp cut before the grip closes)
    from fabric_jax.humans.spec import state

    unstored = (np.asarray(steps.human_action)[valid] == 0) & (np.asarray(steps.human_state)[valid]
                                                               != state("GlobalSuccess"))
    assert unstored.any() and not np.any(codes[unstored] & 4), codes[unstored]


def test_grasp_planning_gets_an_answer_that_follows_expertise():
    """graspPlanning (effect on): an expert goes on itself (Evaluating), a beginner leaves the cube
    to the robot (TaskRobot) with plan_answer (0, 1); with the effect off nothing changes."""
    from fabric_jax.humans.model import HumanConfig, human_step, initial_state
    from fabric_jax.humans.spec import robot_action, state

    cfg = HumanConfig(temperature=0.5, epsilon=0.0)
    keys = jax.random.split(jax.random.key(2), 200)
    plan = robot_action("graspPlanning")
    on = jnp.asarray([0.0, 1.0, 0.0, 1.0, 1.0])

    def pre_states(traits, effect):
        hp = make_params(jnp.asarray(traits, jnp.float32), None, cfg)
        return jax.vmap(lambda k: human_step(k, hp, initial_state(), plan, effect, jnp.asarray([0.0, 1.0]))[0].s)(keys)

    expert = np.asarray(pre_states([1.0, 1.0, 1.0, 1.0], on))
    beginner = np.asarray(pre_states([0.0, 1.0, 1.0, 1.0], on))
    # a beginner handed over ends in TaskRobot (or where its action from there leads) far more often
    # than an expert, who goes on from Evaluating (its policy grasps there), or than without the effect
    off = np.asarray(pre_states([0.0, 1.0, 1.0, 1.0], jnp.asarray([0.0, 1.0, 0.0, 1.0, 0.0])))
    tr = state("TaskRobot")
    assert np.mean(beginner == tr) > np.mean(expert == tr) + 0.15
    assert np.mean(beginner == tr) > np.mean(off == tr) + 0.15


def test_a_warning_stops_the_robots_take_over_in_the_event_backend(library):
    """A robot grasp no longer places the cube at once: it needs its duration, and a warning stops it."""
    from fabric_jax.humans.spec import state
    from fabric_jax.sim.rollout import EventBackend

    sc = st.user_study_scenario(n_tasks=1)
    env = st.setting_env_params("user_study", sc, calibrated=False).replace(
        event_robot_grasp_median=jnp.float32(5.0), event_robot_grasp_sigma=jnp.float32(0.0))
    ctx = EventBackend.task_context(env, sc, jnp.float32(1.0), jnp.float32(0.0))
    e0 = EventBackend.init(None, ctx, sc, 0)
    from fabric_jax.humans.model import initial_state

    hs = initial_state().replace(s=jnp.int32(state("RobotInterfered")))
    keys = tuple(jax.random.split(jax.random.key(0), 4))
    idle, warn, grasp = jnp.int32(2), jnp.int32(4), jnp.int32(ctl.GRASP)
    r1 = EventBackend.resolve(keys, ctx, e0, grasp, idle, initial_state(), hs, sc, True)
    assert int(r1.placed_by) == 0 and float(r1.env["rcarry"]) > 0  # 5 s take-over, the step ends at the 3 s timeout
    r2 = EventBackend.resolve(keys, ctx, r1.env, ctl.IDLE, warn, hs, hs, sc, True)
    assert int(r2.placed_by) == 0 and float(r2.env["rcarry"]) == 0.0  # the warning stopped it
    r3 = EventBackend.resolve(keys, ctx, r1.env, ctl.IDLE, idle, hs, hs, sc, True)
    assert int(r3.placed_by) == 2  # without a warning the robot finishes and places the cube


def test_simulation_study_experiment_builds_the_studys_humans():
    """experiment=simulation_study's humans are sim.study.simulation_human_config() (the calibrated ones: the same
    temperature, epsilon, horizon, leaf, sampler rules and no fatigue); the default run keeps the solved-Q humans."""
    from hydra import compose, initialize_config_dir

    from fabric_jax.humans.model import Rules
    from pipelines import common
    from pipelines.app import CONF_DIR
    from pipelines.config import ConfigError, check_config

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        sim = compose(config_name="config", overrides=["experiment=simulation_study"])
        default = compose(config_name="config")
    assert common.human_config(sim) == st.simulation_human_config()
    hc = common.human_config(default)
    assert (hc.horizon, hc.rules) == (0, Rules())
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        bad = compose(config_name="config", overrides=["experiment=simulation_study", "humans.leaf=last"])
        worse = compose(config_name="config", overrides=["experiment=simulation_study",
                                                         "library.reactive_rules=psychic"])
    with pytest.raises(ConfigError, match="humans.leaf='last'"):
        check_config(bad)
    # its reactive robot is the original simulator's (sim.study.SIM_REACTIVE); the default run keeps the triggers
    assert dict(reactive_rules=sim.library.reactive_rules, reactive_time_limit=sim.library.reactive_time_limit) == \
        st.SIM_REACTIVE
    assert (default.library.reactive_rules, default.library.reactive_time_limit) == ("triggers", 8.0)
    with pytest.raises(ConfigError, match="library.reactive_rules='psychic'"):
        check_config(worse)


def test_event_sensing_of_the_original_sampler_keeps_a_walked_away_human_out_of_range_while_it_idles():
    """The original's observation agent (human in range / object visible / not acting): a walkAway reads as
    looking around alone, idling while away as nothing at all, and the grasp, look around or warning that brings
    the human back as detected (the look around facing the station: detected + idle). At the station a look around
    is detected + looking around + idle. Without the sampler (user study) Recovery is out of range."""
    from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES
    from fabric_jax.sim.event import true_observables

    a = {n: jnp.int32(HUMAN_ACTIONS.index(n)) for n in HUMAN_ACTIONS}
    rec, task = jnp.int32(HUMAN_STATES.index("Recovery")), jnp.int32(HUMAN_STATES.index("TaskHuman"))

    def code(act, s, away, sampler=True):
        t5, nxt = true_observables(a[act], s, jnp.bool_(away), sampler)
        names = "DLGWI"
        return "".join(n if b else "." for n, b in zip(names, np.asarray(t5))), bool(nxt)

    assert code("lookAround", task, False) == ("DL..I", False)
    assert code("idle", task, False) == ("D...I", False)
    assert code("graspAttempt", task, False) == ("D.G..", False)
    assert code("warnRobot", task, False) == ("D..W.", False)
    assert code("walkAway", task, False) == (".L...", True)
    assert code("walkAway", rec, True) == (".L...", True)
    assert code("idle", rec, True) == (".....", True)
    assert code("lookAround", rec, True) == ("D...I", False)
    assert code("graspAttempt", rec, True) == ("D.G..", False)
    assert code("warnRobot", rec, True) == ("D..W.", False)
    assert code("idle", rec, False) == ("D...I", False)  # in Recovery without having walked away: at the station
    # the user study's rules: Recovery is out of range whatever the action, a walk-away too
    assert code("idle", rec, False, sampler=False) == (".....", False)
    assert code("lookAround", task, False, sampler=False) == ("DL..I", False)
    assert code("walkAway", task, False, sampler=False) == (".....", False)


def _d(t5):
    return "".join(n if b else "." for n, b in zip("DLGWI", np.asarray(t5)))


def test_the_original_samplers_sensing_rules_each_change_the_code():
    """R1 a grasp that does not store the package reads failed; R2 a warning right after a look around / a grasp
    keeps its looking / grasp bits (and the grasp's outcome); R3 a grasp in the step the package ends unstored
    reads detected + idle. Each only with its Rules flag, which needs the original's sampler."""
    import dataclasses as dc

    from fabric_jax.humans.model import MC_SAMPLER_RULES, SAMPLER_SENSING, Rules
    from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES
    from fabric_jax.sim.event import sensed_grasp_failed, true_observables

    a = {n: jnp.int32(HUMAN_ACTIONS.index(n)) for n in HUMAN_ACTIONS}
    s = {n: jnp.int32(HUMAN_STATES.index(n)) for n in ("TaskHuman", "GlobalSuccess", "FailedToGrasp")}
    off = dc.replace(MC_SAMPLER_RULES, **{f: False for f in SAMPLER_SENSING})
    on = {f: dc.replace(off, **{f: True}) for f in SAMPLER_SENSING}
    f = jnp.bool_(False)
    # R1
    r1 = on["sense_unstored_grasp_fails"]
    assert not bool(sensed_grasp_failed(a["graspAttempt"], s["TaskHuman"], off))
    assert bool(sensed_grasp_failed(a["graspAttempt"], s["TaskHuman"], r1))
    assert not bool(sensed_grasp_failed(a["graspAttempt"], s["GlobalSuccess"], r1))
    assert bool(sensed_grasp_failed(a["graspAttempt"], s["FailedToGrasp"], off))
    # R2
    r2 = on["sense_warn_keeps_bits"]

    def warn(rules, prev, prev_failed=False):
        t5, _ = true_observables(a["warnRobot"], s["TaskHuman"], f, True, rules, jnp.int32(prev))
        return _d(t5), bool(sensed_grasp_failed(a["warnRobot"], s["TaskHuman"], rules, jnp.int32(prev),
                                                jnp.bool_(prev_failed)))

    assert warn(off, a["lookAround"]) == ("D..W.", False)
    assert warn(r2, a["lookAround"]) == ("DL.W.", False)
    assert warn(off, a["graspAttempt"], True) == ("D..W.", False)
    assert warn(r2, a["graspAttempt"], True) == ("D.GW.", True)
    assert warn(r2, a["graspAttempt"], False) == ("D.GW.", False)
    assert warn(r2, -1) == warn(r2, a["idle"]) == ("D..W.", False)  # first step of a package / after an idle
    # R3
    r3 = on["sense_withdrawn_grasp_idle"]
    grasp = lambda rules, ends: _d(true_observables(a["graspAttempt"], s["TaskHuman"], f, True, rules,
                                                    jnp.int32(-1), jnp.bool_(ends))[0])
    assert grasp(off, True) == grasp(r3, False) == "D.G.."
    assert grasp(r3, True) == "D...I"
    for fl in SAMPLER_SENSING:
        with pytest.raises(ValueError, match=f"Rules.{fl}"):
            Rules(**{fl: True})
    with pytest.raises(ValueError, match="sensing_rules"):
        st.simulation_human_config(sensing_rules=("R4",))
    assert st.sensing_rules_of(st.simulation_human_config(sensing_rules=("R1", "R3")).rules) == ("R1", "R3")


def test_event_backend_follows_the_sampler_sensing_rules_and_the_user_study_does_not():
    """The event backend's steps under the rules: a grasp that leaves the human in TaskHuman reads failed (R1),
    the warning after it keeps the failed grasp (R2, the previous action carried in the backend's state), and a
    grasp while the robot stores the package reads detected + idle (R3); without the rules, and in the user study
    (no sampler), none of this."""
    from fabric_jax.humans.model import initial_state
    from fabric_jax.humans.spec import state
    from fabric_jax.sim.rollout import EventBackend

    keys = tuple(jax.random.split(jax.random.key(0), 4))
    hs = initial_state().replace(s=jnp.int32(state("TaskHuman")))
    ga, warn = jnp.int32(0), jnp.int32(4)

    def run(sc, setting):
        env = st.setting_env_params(setting, sc, calibrated=False).replace(
            event_robot_grasp_median=jnp.float32(0.05), event_robot_grasp_sigma=jnp.float32(0.0),
            robot_grasp_success=jnp.float32(1.0))
        ctx = EventBackend.task_context(env, sc, jnp.float32(1.0), jnp.float32(0.0))
        e0 = EventBackend.init(None, ctx, sc, 0)
        g = EventBackend.resolve(keys, ctx, e0, ctl.IDLE, ga, hs, hs, sc, True)
        w = EventBackend.resolve(keys, ctx, g.env, ctl.IDLE, warn, hs, hs, sc, True)
        t = EventBackend.resolve(keys, ctx, e0, ctl.GRASP, ga, hs, hs, sc, True)
        assert int(t.placed_by) == 2 and not bool(g.sub_success | g.sub_fail)
        return (_d(g.true5), bool(g.grasp_failed)), (_d(w.true5), bool(w.grasp_failed)), _d(t.true5)

    rules = st.simulation_human_config(sensing_rules=("R1", "R2", "R3"))
    assert run(st.simulation_scenario(n_tasks=1, human_config=rules), "simulation_study") == (
        ("D.G..", True), ("D.GW.", True), "D...I")
    none = st.simulation_human_config(sensing_rules=())
    assert run(st.simulation_scenario(n_tasks=1, human_config=none), "simulation_study") == (
        ("D.G..", False), ("D..W.", False), "D.G..")
    assert run(st.user_study_scenario(n_tasks=1), "user_study") == (
        ("D.G..", False), ("D..W.", False), "D.G..")


def test_a_human_success_during_a_takeover_ends_the_package_stored_by_the_robot_only_under_its_rule():
    """Rules.takeover_ends_on_human_success: the robot is carrying the cube (a take-over longer than the step) when
    the human's grasp reaches GlobalSuccess in its MDP: with the rule the package ends now, stored by the robot (and
    the grasp reads detected + idle under R3); without it the robot goes on carrying and nothing ends."""
    from fabric_jax.humans.model import Rules, initial_state
    from fabric_jax.humans.spec import state
    from fabric_jax.sim.rollout import EventBackend

    keys = tuple(jax.random.split(jax.random.key(1), 4))
    before = initial_state().replace(s=jnp.int32(state("Evaluating")))
    after = before.replace(s=jnp.int32(state("GlobalSuccess")))

    def step(on):
        sc = st.simulation_scenario(n_tasks=1, human_config=st.simulation_human_config(
            takeover_ends_on_human_success=on))
        env = st.setting_env_params("simulation_study", sc, calibrated=False)
        ctx = EventBackend.task_context(env, sc, jnp.float32(1.0), jnp.float32(0.0))
        e0 = dict(EventBackend.init(None, ctx, sc, 0), rcarry=jnp.float32(20.0))  # 20 s of take-over left
        return EventBackend.resolve(keys, ctx, e0, ctl.IDLE, jnp.int32(0), before, after, sc, True)

    on, off = step(True), step(False)
    assert int(on.placed_by) == 2 and bool(on.sub_success) and _d(on.true5) == "D...I"
    assert int(off.placed_by) == 0 and not bool(off.sub_success | off.sub_fail)
    assert float(off.env["rcarry"]) > 0 and float(on.env["rcarry"]) == 0.0
    assert float(on.duration) == pytest.approx(float(off.duration))  # the step lasts as long: the human's grasp
    with pytest.raises(ValueError, match="Rules.takeover_ends_on_human_success"):
        Rules(takeover_ends_on_human_success=True)
    assert not st.simulation_human_config().rules.takeover_ends_on_human_success  # off by default


def test_logged_action_humans_learn_only_from_the_fit_cells_without_defects():
    """sim.study.logged_action_counts sums a type's logged actions over its fit cells that hold no defective task
    (held-out cells never lend theirs), and simulation_study hands them to humans of HumanConfig.action_prior."""
    from fabric_jax.fidelity.human_actions import human_action_counts
    from fabric_jax.fidelity.metrics import cell_split
    from fabric_jax.fidelity.reference import reference_defects
    from fabric_jax.humans.spec import HUMAN_STATES

    L = human_action_counts()
    c = st.logged_action_counts(st.SIM_TYPES)
    full = np.asarray(L.counts, np.float64)
    pi = [list(L.policy_names).index(p) for p in st.SIM_POLICIES]
    ti = [list(L.type_names).index(t) for t in st.SIM_TYPES]
    full = full[np.ix_(pi, ti)]
    use = cell_split(14, 10) & reference_defects().clean_mask(st.SIM_POLICIES, st.SIM_TYPES)
    assert c.shape == (10, len(HUMAN_STATES), 5)
    np.testing.assert_allclose(c.sum((1, 2)), (full.sum((2, 3)) * use).sum(0))
    assert 0 < c.sum() < 0.6 * full.sum()  # about half the logged actions: the fit half
    j = st.SIM_TYPES.index("beginner_nontired_collaborative")  # policy6 x it is a defective fit cell
    assert c[j].sum() == pytest.approx(sum(full[p, j].sum() for p in range(14) if use[p, j]))
    hc = st.simulation_human_config(**st.SIM_LOGGED_HUMANS)
    assert hc.action_prior == 2.0 and hc.belief_weight == 0.0
    with pytest.raises(ValueError, match="no logged actions"):
        st.logged_action_counts(["nobody"])
