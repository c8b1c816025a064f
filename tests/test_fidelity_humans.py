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
        h = M.initial_state().replace(s=jnp.int32(s))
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
    # Evaluating under graspAttempt: the 0.01 entries are gone, the success keeps its lead
    row, w = T[a_("graspAttempt"), s_("Evaluating")], W[a_("graspAttempt"), s_("Evaluating")]
    assert np.all(w[row <= row.min() + 1e-7] == 0)
    assert w[s_("GlobalSuccess")] > row[s_("GlobalSuccess")]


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
    b = M.make_params(t, None, M.HumanConfig(temperature=cfg.temperature, epsilon=cfg.epsilon))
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
