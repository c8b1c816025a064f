"""The original simulator's human sampler (``humans.model.MC_SAMPLER_RULES``): its tables and step rules."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.humans import model as M
from fabric_jax.humans.spec import action as a_
from fabric_jax.humans.spec import robot_action as r_
from fabric_jax.humans.spec import state as s_
from fabric_jax.sim import study as st

N = 2000


@pytest.fixture(scope="module")
def types():
    _, files = st.simulation_files()
    return {f.stem: M.load_reference_type(f) for f in files}


@pytest.fixture(scope="module")
def step():
    cfg = st.simulation_human_config()

    @jax.jit
    def run(params, s, r, keys):
        h = M.start_task(M.initial_state(), cfg)  # the study's humans act on a belief: it starts where they are
        h = h.replace(s=jnp.int32(s), belief=None if h.belief is None else jax.nn.one_hot(s, h.belief.shape[-1]))
        return jax.vmap(lambda k: M.human_step(k, params, h, r, jnp.ones(5), None))(keys)

    return cfg, run


def test_sampler_tables_move_the_impossible_mass_and_drop_what_the_original_redraws(types):
    T = np.asarray(types["expert_nontired_collaborative"].T)
    W = np.asarray(M.sampler_tables(T))
    np.testing.assert_allclose(W.sum(-1), 1.0, atol=1e-6)
    live = [s for s in range(W.shape[1]) if s not in M.TERMINAL_STATES]  # the sampler never draws from the ends
    assert np.all(W[:, live, s_("GlobalFail")] == 0)
    rows = [s for s in live if s != s_("RobotInterfered")]
    assert np.all(W[:, rows, s_("RobotInterfered")] == 0)
    assert np.all(W[[a for a in range(W.shape[0]) if a != a_("graspAttempt")]][:, live, s_("GlobalSuccess")] == 0)
    # Evaluating under graspAttempt: the success keeps its lead
    row, w = T[a_("graspAttempt"), s_("Evaluating")], W[a_("graspAttempt"), s_("Evaluating")]
    assert w[s_("GlobalSuccess")] > row[s_("GlobalSuccess")]
    # the default keeps the files' 0.01 entries possible (the smallest entry is TaskRobot's 0)
    assert np.all(W[a_("idle"), s_("TaskHuman"), [s_("NoAttention"), s_("Tired")]] > 0)


def test_sampler_tables_without_taskrobot_drop_every_001_entry_as_the_original(types):
    """Rules.sampler_min_without_taskrobot: the original read the table without TaskRobot, so a row's smallest
    entries are its 0.01 ones: all gone, TaskRobot never drawn."""
    T = np.asarray(types["expert_nontired_collaborative"].T)
    W = np.asarray(M.sampler_tables(T, without_taskrobot=True))
    np.testing.assert_allclose(W.sum(-1), 1.0, atol=1e-6)
    own = [s for s in range(T.shape[-1]) if s != s_("TaskRobot")]
    for a in range(T.shape[0]):
        for s in own:
            row = T[a, s, own]
            if row.min() < row.max():
                assert np.all(W[a, s, np.asarray(own)[row <= row.min() + 1e-7]] == 0), (a, s)
    assert np.all(W[:, own, s_("TaskRobot")] == 0)
    # an expert idling in TaskHuman stays there or evaluates, nothing else (the original's logs: 0.14 / 0.86 of 557)
    assert set(np.flatnonzero(W[a_("idle"), s_("TaskHuman")]).tolist()) == {s_("TaskHuman"), s_("Evaluating")}
    rules = M.Rules(mc_sampler=True, sampler_min_without_taskrobot=True)
    p = M.make_params(types["expert_nontired_collaborative"], None, M.HumanConfig(rules=rules))
    np.testing.assert_array_equal(np.asarray(p.T_r[0]), W)
    with pytest.raises(ValueError, match="sampler_min_without_taskrobot"):
        M.Rules(sampler_min_without_taskrobot=True)


def test_sampler_step_follows_the_original_rules(types, step):
    cfg, run = step
    keys = jax.random.split(jax.random.PRNGKey(0), N)
    p = M.make_params(types["distracted_noncollaborative"], None, cfg)
    for s in ("TaskHuman", "Evaluating", "NoAttention", "FailedToGrasp"):
        hs, a = run(p, s_(s), r_("idle"), keys)
        nxt, a = np.asarray(hs.s), np.asarray(a)
        assert not np.any(nxt == s_("GlobalFail")) and not np.any(nxt == s_("RobotInterfered"))
        assert np.all(nxt[a == a_("walkAway")] == s_("Recovery"))
        assert np.all(a[nxt == s_("GlobalSuccess")] == a_("graspAttempt"))
    hs, a = run(p, s_("TaskHuman"), r_("idle"), keys)
    assert not np.any(np.asarray(a) == a_("warnRobot"))  # a warning in TaskHuman is carried out as an idle
    hs, a = run(p, s_("Evaluating"), r_("point"), keys)
    nxt, a = np.asarray(hs.s), np.asarray(a)
    moved = (a != a_("walkAway")) & (nxt != s_("GlobalSuccess")) & (a != a_("graspAttempt"))
    assert moved.any() and np.all(nxt[moved] == s_("Evaluating"))
    hs, a = run(p, s_("Evaluating"), r_("grasp"), keys)
    nxt, a = np.asarray(hs.s), np.asarray(a)
    W = np.asarray(p.T_r[0])
    other = (a != a_("walkAway")) & (nxt != s_("GlobalSuccess"))
    assert np.all(W[a[other], s_("RobotInterfered"), nxt[other]] > 0)  # drawn from RobotInterfered's row
    assert np.all(np.asarray(hs.interfered))
    hs, a = run(p, s_("Recovery"), r_("idle"), keys)  # only a grasp's drawn outcome leaves Recovery
    assert np.all(np.asarray(hs.s)[np.asarray(a) != a_("graspAttempt")] == s_("Recovery"))


def test_sampler_humans_plan_with_the_file_tables(types, step):
    cfg, _ = step
    t = types["beginner_tired_noncollaborative"]
    a = M.make_params(t, None, cfg)
    b = M.make_params(t, None, M.HumanConfig(temperature=cfg.temperature, epsilon=cfg.epsilon, horizon=cfg.horizon,
                                             leaf=cfg.leaf))  # the same planner, without the sampler's rules
    np.testing.assert_allclose(np.asarray(a.Q), np.asarray(b.Q), rtol=1e-6)
    assert not np.allclose(np.asarray(a.T_r[0]), np.asarray(t.T))


def test_simulation_study_types_order_like_the_original_on_a_small_grid(types):
    """Human alone, the 10 published types, 30 packages: the recorded code histograms (the original's definition)
    order the types as the original's observation model does: experts "detected + grasped" more than beginners,
    the distracted "detected + looking around + idle" more than the experts, the tired beginners idle most."""
    from fabric_jax.fidelity.calibration import summary_cells
    from fabric_jax.fidelity.reference import reference_models
    from fabric_jax.models.io import load_model
    from fabric_jax.sim import controllers as ctl
    from tests.cheap_policy import immediate_reward_policy

    pol_files, type_files = st.simulation_files()
    m = load_model(pol_files[0])
    rp = jax.tree_util.tree_map(lambda x: x[None], ctl.make_robot_policy(ctl.NONE, m, immediate_reward_policy(m)))
    from fabric_jax.abps.library import types_from_files

    humans, names = types_from_files(type_files)
    sc = st.simulation_scenario(n_tasks=30, max_steps=16, log_steps=False)
    env = st.setting_env_params("simulation_study", sc, calibrated=False)
    s = st.run_study(jax.random.PRNGKey(0), rp, humans, sc, env, n_seeds=1)
    hist, _ = summary_cells(s, 1, len(names))
    h = hist[0, 0]  # (T, 64)
    ref = reference_models().histograms.mean(0)[[reference_models().type_index(n) for n in names]]
    grasped, look_idle, idle = 1 | 4, 1 | 2 | 32, 1 | 32
    idx = {n: i for i, n in enumerate(names)}
    experts = [idx["expert_nontired_collaborative"], idx["expert_nontired_noncollaborative"]]
    beginners = [idx["beginner_tired_collaborative"], idx["beginner_tired_noncollaborative"]]
    distracted = [idx["distracted_collaborative"], idx["distracted_noncollaborative"]]
    for H in (ref, h):  # the original's ordering, then ours
        assert H[experts, grasped].min() > H[beginners, grasped].max()
        assert H[distracted, look_idle].min() > H[experts, look_idle].max()
        assert H[beginners, idle].min() > H[experts, idle].max()
    np.testing.assert_allclose(h.sum(-1), 1.0, atol=1e-5)


# --------------------------------------------------------------------------- the original's logged human actions


def _bench_likelihood():
    import importlib.util
    from pathlib import Path

    f = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_human_likelihood.py"
    spec = importlib.util.spec_from_file_location("bench_human_likelihood", f)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_shipped_human_action_counts_cover_the_study():
    from fabric_jax.fidelity.human_actions import human_action_counts

    c = human_action_counts()
    assert c.counts.shape == (len(st.SIM_POLICIES), len(st.SIM_TYPES), 12, 5)
    assert c.policy_names == st.SIM_POLICIES and c.type_names == st.SIM_TYPES
    assert c.n_actions_logged == 27592
    assert (c.counts.sum((2, 3)) > 0).sum() >= 112  # cells with logged actions
    # the original never draws from the end states, and its sampler carries a warn in TaskHuman out as an idle
    assert c.counts[:, :, list(M.TERMINAL_STATES)].sum() == 0
    assert c.counts[:, :, s_("TaskHuman"), a_("warnRobot")].sum() == 0


def test_action_loglik_counts_only_the_cells_given_and_refuses_bad_input():
    from fabric_jax.fidelity.human_actions import action_loglik

    counts = np.zeros((2, 1, 12, 5), np.int64)
    counts[0, 0, 0, 2] = 3  # cell (0, 0): three idles in TaskHuman
    counts[1, 0, 0, 0] = 1  # cell (1, 0): one grasp
    pi = np.full((1, 12, 5), 0.1)
    pi[0, 0] = [0.5, 0.0, 0.5, 0.0, 0.0]
    assert action_loglik(pi, counts, np.array([[True], [False]])) == pytest.approx(np.log(0.5))
    pi[0, 0] = [0.0, 0.0, 1.0, 0.0, 0.0]
    assert action_loglik(pi, counts, np.array([[True], [False]])) == pytest.approx(0.0)
    assert action_loglik(pi, counts) == -np.inf  # a logged grasp the model cannot produce
    with pytest.raises(ValueError, match="shape"):
        action_loglik(pi[:, :5], counts)
    with pytest.raises(ValueError, match="no logged action"):
        action_loglik(pi, counts, np.zeros((2, 1), bool))
    with pytest.raises(ValueError, match="non-finite"):
        action_loglik(np.full((1, 12, 5), np.nan), counts)


def test_raw_log_parser_counts_each_action_once(tmp_path):
    head = ("rosbagTimestamp,task_id,step_count,who_reports,update_received_time,secs,nsecs,human_model,"
            "action_taken_time,secs,nsecs,taken_action,belief_state,real_state,isEstimationCorrect,warnings_count,"
            "real_obs_received,obs_with_noise,human_observables,task_status,who_succeeded,robot_model,"
            "immediate_reward,total_disc_reward,robot_belief")
    q = lambda x: f'"""{x}"""'  # noqa: E731
    typ, pol = q("expert_tired_collaborative.POMDPx"), q("policy3.pomdpx")

    def row(who, step, a="''", s="''", t=(0, 0), human="''", robot="''"):
        return (f"1.5E+18,1,{step},{q(who)},,1,2,{human},,{t[0]},{t[1]},{a},{s},{s},True,0,'','',[],'',''"
                f",{robot},'','',[]")

    lines = [head, row("MANAGER", 0, human=typ, robot=pol),
             row("HUMAN", 0, q(2), q("TaskHuman"), (10, 1), typ), row("HUMAN", 1, q(0), q("Evaluating"), (11, 5), typ),
             row("HUMAN", 2, q(0), q("Evaluating"), (11, 5), typ)]  # the repeat after the task's end
    (tmp_path / "part.csv").write_text("\n".join(lines) + "\n")
    c = _bench_likelihood().parse_raw_logs(tmp_path)
    i, j = st.SIM_POLICIES.index("policy3"), st.SIM_TYPES.index("expert_tired_collaborative")
    assert c.sum() == 2
    assert c[i, j, s_("TaskHuman"), a_("idle")] == 1 and c[i, j, s_("Evaluating"), a_("graspAttempt")] == 1
    (tmp_path / "part.csv").write_text("\n".join(lines[:2] + [lines[2].replace("TaskHuman", "Nowhere")]) + "\n")
    with pytest.raises(ValueError, match="Nowhere"):
        _bench_likelihood().parse_raw_logs(tmp_path)


def test_simulation_humans_explain_the_logged_actions_better_than_the_solved_q():
    """The study's humans (bounded lookahead) against the solved-Q softmax on the held-out half of the cells."""
    import dataclasses

    from fabric_jax.abps.library import types_from_files
    from fabric_jax.fidelity.human_actions import action_loglik, human_action_counts
    from fabric_jax.fidelity.metrics import cell_split

    _, files = st.simulation_files()
    humans, _ = types_from_files(files)
    c = human_action_counts().counts
    held = ~cell_split(*c.shape[:2])
    cfg = st.simulation_human_config()
    ours = M.executed_action_probs(M.make_params_batch(humans, config=cfg).pi, cfg.rules)
    solved = M.executed_action_probs(
        M.make_params_batch(humans, config=dataclasses.replace(cfg, horizon=0)).pi, cfg.rules)
    l_ours, l_solved = action_loglik(np.asarray(ours), c, held), action_loglik(np.asarray(solved), c, held)
    assert cfg.horizon > 0
    assert l_ours > l_solved + 0.05, (l_ours, l_solved)
    assert l_ours > np.log(1 / 5) + 0.5  # far from uniform choice
