"""Simulated humans: robot-action rules, responsive dynamics, reference types, likelihood, jit/vmap at scale."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.humans import likelihood as L
from fabric_jax.humans import model as M
from fabric_jax.humans import spec
from fabric_jax.models.pomdp import MDP, check
from fabric_jax.humans.model import HumanConfig, Rules, make_params

s_, a_, r_ = spec.state, spec.action, spec.robot_action


@pytest.fixture(scope="module")
def known():
    types = M.known_types()
    return types, M.make_params_batch(types)


def test_known_types_are_the_16_named_corners(known):
    types, params = known
    assert len(types.names) == 16 and len(set(types.names)) == 16
    assert types.names[15] == "expert/stamina-high/attentive/collaborative"
    assert types.names[0] == "beginner/stamina-low/distracted/noncollaborative"
    assert set(np.unique(np.asarray(types.traits))) == {0.0, 1.0}
    assert bool(np.all(params.vi_converged))


def test_sample_types_draw_interior_points():
    t = np.asarray(M.sample_types(jax.random.PRNGKey(0), 200).traits)
    assert t.shape == (200, 4) and np.all((t > 0) & (t < 1))
    u = np.asarray(M.sample_types(jax.random.PRNGKey(1), 200, "uniform", low=0.2, high=0.4).traits)
    assert np.all((u >= 0.2) & (u <= 0.4))
    with pytest.raises(ValueError, match="distribution"):
        M.sample_types(jax.random.PRNGKey(0), 3, "gauss")


def test_bad_traits_are_refused_with_type_and_trait():
    with pytest.raises(ValueError, match=r"trait stamina of type 1 is 1.5"):
        M.make_params_batch(np.array([[0.5] * 4, [0.5, 1.5, 0.5, 0.5]]))


def test_robot_rules(known):
    _, P = known
    p = jax.tree_util.tree_map(lambda x: np.asarray(x[15]), P)
    task = [s_(n) for n in M.TASK_STATES]
    assert np.all(p.pre[r_("grasp"), task] == s_("RobotInterfered"))
    assert np.all(p.pre[r_("point"), task] == s_("Evaluating"))
    assert p.pre[r_("grasp"), s_("Recovery")] == s_("Recovery")
    for r in ("idle", "cancel"):
        np.testing.assert_allclose(p.T_r[r_(r), a_("warnRobot")][task, s_("RobotIsWarned")], 1.0)
    assert p.T_r[r_("grasp"), a_("warnRobot"), s_("RobotInterfered"), s_("RobotIsWarned")] < 1.0
    np.testing.assert_allclose(p.T_r[:, :, s_("Recovery"), s_("Recovery")], 1.0)  # absorbing
    gs = p.T_r[:, :, :, s_("GlobalSuccess")]
    no_grasp = np.ones(gs.shape, bool)
    no_grasp[:, a_("graspAttempt")] = False
    no_grasp[r_("grasp")] = False
    no_grasp[:, :, [s_("RobotInterfered"), s_("TaskRobot"), s_("GlobalSuccess")]] = False
    assert np.all(gs[no_grasp] == 0) and gs[r_("idle"), a_("graspAttempt"), s_("Evaluating")] > 0.5
    for r in range(spec.R_A):
        for a in range(spec.A):
            np.testing.assert_allclose(p.T_r[r, a].sum(-1), 1.0, atol=1e-5)


def test_rules_can_be_switched_off():
    cfg = M.HumanConfig(rules=M.Rules(robot_effects=False, warn_received=False, recovery_absorbing=False,
                                      success_needs_grasp=False))
    p = M.make_params(np.ones(4, np.float32), None, cfg)
    np.testing.assert_array_equal(p.pre, np.tile(np.arange(12), (5, 1)))
    np.testing.assert_allclose(p.T_r, np.broadcast_to(p.T, p.T_r.shape))


def test_drop_impossible_removes_the_001_entries():
    p = M.make_params(np.ones(4, np.float32), None, M.HumanConfig(rules=M.Rules(drop_impossible=True)))
    T = np.asarray(p.T)
    assert not np.any((T > 0) & (T <= 0.0100001))
    np.testing.assert_allclose(T.sum(-1), 1.0, atol=1e-5)


def test_fatigue_moves_look_around_and_idle_toward_tired():
    x = np.ones(4, np.float32)
    fresh = M.make_params(x, M.initial_state(k_t=0))
    worn = M.make_params(x, M.initial_state(k_t=20))
    spent = M.make_params(x, M.initial_state(k_t=80))
    for a, s in (("lookAround", "TaskHuman"), ("idle", "Evaluating"), ("idle", "TaskHuman")):
        v = [float(p.T[a_(a), s_(s), s_("Tired")]) for p in (fresh, worn, spent)]
        assert v[0] < v[1] < v[2], (a, s, v)
    np.testing.assert_allclose(np.asarray(spent.eff_traits), [1, 0, 1, 1])
    # grasp outcomes (expertise) are untouched by fatigue
    np.testing.assert_allclose(fresh.T[a_("graspAttempt")], spent.T[a_("graspAttempt")])
    off = M.make_params(x, M.initial_state(k_t=80), M.HumanConfig(fatigue=False))
    np.testing.assert_allclose(off.T, fresh.T)


def test_annoyance_moves_idle_after_interference_toward_warning():
    x = np.ones(4, np.float32)
    calm = M.make_params(x, M.initial_state(k_t=10, n_r=0))
    cross = M.make_params(x, M.initial_state(k_t=10, n_r=10))
    i, ri, w = a_("idle"), s_("RobotInterfered"), s_("WarningTheRobot")
    assert float(cross.T[i, ri, w]) > float(calm.T[i, ri, w])
    np.testing.assert_allclose(np.asarray(cross.eff_traits)[3], 0.0)
    np.testing.assert_allclose(cross.T[a_("lookAround")], calm.T[a_("lookAround")])
    off = M.make_params(x, M.initial_state(k_t=10, n_r=10), M.HumanConfig(annoyance=False))
    np.testing.assert_allclose(off.T, calm.T)


def test_next_task_carries_history():
    st = M.initial_state().replace(interfered=jnp.bool_(True), s=jnp.int32(s_("GlobalFail")))
    nx = M.next_task(st)
    assert (int(nx.k_t), int(nx.n_r), bool(nx.interfered), int(nx.s)) == (1, 1, False, s_("TaskHuman"))


def test_human_step_follows_robot_grasp_and_counts_interference(known):
    _, P = known
    p = jax.tree_util.tree_map(lambda x: x[15], P)
    keys = jax.random.split(jax.random.PRNGKey(3), 256)
    st = M.initial_state()
    new, a = jax.vmap(M.human_step, in_axes=(0, None, None, None))(keys, p, st, r_("grasp"))
    # from RobotInterfered the successors are those of the RobotInterfered rows
    reach = np.asarray(p.T_r[r_("grasp"), :, s_("RobotInterfered")]).max(0) > 0
    assert np.all(reach[np.asarray(new.s)]) and bool(np.all(new.interfered))
    assert np.all(np.asarray(new.t) == 1)


def test_action_noise_gives_diverse_behaviour():
    q = jnp.array([[1.0, 0.0], [0.0, 0.0], [0.5, 0.0]])  # (A=3, S=2)
    greedy = np.asarray(M.action_probs(q, 0.0, 0.0))
    np.testing.assert_allclose(greedy[0], [1, 0, 0])
    soft = np.asarray(M.action_probs(q, 1.0, 0.0))
    assert 0 < soft[0, 1] < soft[0, 2] < soft[0, 0]
    eps = np.asarray(M.action_probs(q, 0.0, 0.3))
    np.testing.assert_allclose(eps[0], [0.8, 0.1, 0.1])


def test_ground_truth_mapping():
    names = spec.APOMDP_STATES
    st = M.initial_state()
    for h, want in (("Tired", "MayBeTired"), ("NoAttention", "NoFocus"), ("GlobalSuccess", "GlobalSuccess"),
                    ("RobotIsWarned", "WarningReceived"), ("Evaluating", "HumanDoingOk")):
        assert names[int(M.ground_truth(st.replace(s=jnp.int32(s_(h)))))] == want
    once = st.replace(s=jnp.int32(s_("FailedToGrasp")), n_fail=jnp.int32(1))
    twice = once.replace(n_fail=jnp.int32(2))
    assert names[int(M.ground_truth(once))] == "TaskHuman"
    assert names[int(M.ground_truth(twice))] == "MayNotBeCapable"
    sim11 = tuple(n for n in names if n != "HumanDoingOk")
    assert sim11[int(M.ground_truth(st.replace(s=jnp.int32(s_("Evaluating"))), sim11))] == "TaskHuman"


def test_reference_types_load_and_step(reference_dir):
    paths = sorted((reference_dir / "human_models/sim_types").glob("*.POMDPx"))
    assert len(paths) == 12
    refs = [M.load_reference_type(p) for p in paths]
    for t in refs:
        check(MDP(T=np.asarray(t.T), R=np.asarray(t.R), gamma=float(t.gamma), b0=np.asarray(t.b0)), atol=1e-5)
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[r.replace(name="") if hasattr(r, "replace") else
                                                                    M.TableType(r.T, r.R, r.gamma, r.b0) for r in refs])
    P = M.make_params_batch(stacked)
    assert bool(np.all(P.vi_converged))
    keys = jax.random.split(jax.random.PRNGKey(0), 12)
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (12,)), M.initial_state())
    new, a = jax.jit(jax.vmap(M.human_step, in_axes=(0, 0, 0, None)))(keys, P, states, r_("idle"))
    assert new.s.shape == (12,) and np.all((np.asarray(a) >= 0) & (np.asarray(a) < spec.A))


def test_emission_table_is_a_distribution_over_codes():
    E = np.asarray(L.emission_table())
    np.testing.assert_allclose(E.sum(-1), 1.0, atol=1e-5)
    assert E.min() > 0
    from fabric_jax.models.observations import OBSERVABLES, encode
    clean = np.zeros(9, bool)
    clean[OBSERVABLES.index("human_detected")] = clean[OBSERVABLES.index("warning")] = True
    z = int(encode(clean))
    assert E[a_("warnRobot"), s_("RobotIsWarned")].argmax() == z


def test_likelihood_matrix_is_diagonally_dominant_for_the_16_types(known):
    _, P = known
    Mx, ll = L.likelihood_matrix(jax.random.PRNGKey(0), P, n_seq=32, length=40)
    Mx = np.asarray(Mx)
    assert Mx.shape == (16, 16) and np.all(np.isfinite(Mx))
    own = np.diag(Mx)
    off = Mx.copy()
    np.fill_diagonal(off, -np.inf)
    assert np.all(own > off.max(axis=1)), np.round(off.max(axis=1) - own, 3)


def test_sequence_loglik_masks_padding_and_refuses_bad_codes(known):
    _, P = known
    codes = jnp.array([[1, 17, 129, 0], [1, 17, 0, 0]])
    mask = jnp.array([[True, True, True, False], [True, True, False, False]])
    ll = np.asarray(L.sequence_loglik(P, codes, mask))
    short = np.asarray(L.sequence_loglik(P, codes[:, :2]))
    np.testing.assert_allclose(ll[1], short[1], rtol=1e-5)
    assert np.all(ll[0] < ll[1])
    with pytest.raises(ValueError, match=r"obs_codes\[0, 1\] = 600"):
        L.sequence_loglik(P, np.array([[1, 600]]))


def test_everything_jits_and_vmaps_over_1000_types():
    types = M.sample_types(jax.random.PRNGKey(7), 1000)
    P = M.make_params_batch(types)  # one batched value iteration
    assert P.Q.shape == (1000, spec.A, spec.S) and bool(np.all(P.vi_converged))
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (1000,)), M.initial_state())
    keys = jax.random.split(jax.random.PRNGKey(8), 1000)
    step = jax.jit(jax.vmap(M.human_step))
    new, a = step(keys, P, states, jnp.full((1000,), r_("point")))
    assert new.s.shape == (1000,) and np.all(np.asarray(new.t) == 1)
    codes = jnp.ones((2, 5), jnp.int32)
    ll = np.asarray(L.sequence_loglik(P, codes))
    assert ll.shape == (2, 1000) and np.all(np.isfinite(ll))


# --------------------------------------------------------------------------- bounded lookahead (HumanConfig.horizon)


def _tiny_mdp():
    """2 states, 2 actions: a0 stays (+1 in s0), a1 moves s0 -> s1 (0) where every step pays +3."""
    T = np.zeros((2, 2, 2), np.float32)
    T[0, 0, 0] = T[0, 1, 1] = 1.0
    T[1, 0, 1] = T[1, 1, 1] = 1.0
    R = np.zeros((2, 2, 2), np.float32)
    R[0, 0, :] = 1.0
    R[:, 1, :] = 3.0
    return jnp.asarray(T), jnp.asarray(R)


def test_lookahead_q_is_the_h_step_backup_and_a_short_horizon_is_myopic():
    from fabric_jax.humans.model import lookahead_q, random_policy_value

    T, R = _tiny_mdp()
    g = 0.9
    q1 = np.asarray(lookahead_q(T, R, g, 1, jnp.zeros(2)))
    np.testing.assert_allclose(q1[:, 0], [1.0, 0.0], atol=1e-6)  # one step: staying pays now
    q2 = np.asarray(lookahead_q(T, R, g, 2, jnp.zeros(2)))
    np.testing.assert_allclose(q2[:, 0], [1.0 + g * 1.0, 0.0 + g * 3.0], atol=1e-5)  # two: moving wins
    # the random policy's value solves its Bellman equation; with V* leaves any horizon gives Q*
    vr = np.asarray(random_policy_value(T, R, g))
    r = np.asarray((T * R).sum(-1)).mean(0)
    np.testing.assert_allclose(vr, r + g * np.asarray(T).mean(0) @ vr, atol=1e-4)
    vstar = np.array([g * 3.0 / (1 - g), 3.0 / (1 - g)], np.float32)
    qs = np.asarray(lookahead_q(T, R, g, 3, jnp.asarray(vstar)))
    np.testing.assert_allclose(qs.max(0), vstar, rtol=1e-5)
    with pytest.raises(ValueError, match="horizon"):
        lookahead_q(T, R, g, 0, jnp.zeros(2))


def _tiny_table_type(**kw):
    """The tiny MDP padded into the 12-state, 5-action human shape (states/actions beyond it stay put, reward 0)."""
    from fabric_jax.humans.model import TableType

    T, R = _tiny_mdp()
    Tb = np.tile(np.eye(12, dtype=np.float32), (5, 1, 1))
    Rb = np.zeros((5, 12, 12), np.float32)
    Tb[:2, :2, :2] = np.asarray(T)
    Tb[:2, :2, 2:] = 0
    Rb[:2, :2, :2] = np.asarray(R)
    return TableType(T=jnp.asarray(Tb), R=jnp.asarray(Rb), gamma=jnp.float32(0.9), b0=jnp.eye(12)[0], name="tiny",
                     **kw)


def test_human_config_horizon_changes_the_policy_only_when_asked():
    import dataclasses

    t = _tiny_table_type()
    base = HumanConfig(temperature=0.0, epsilon=0.0, fatigue=False, annoyance=False)
    inf = make_params(t, None, base)
    short = make_params(t, None, dataclasses.replace(base, horizon=1, leaf="zero"))
    assert int(np.argmax(np.asarray(inf.pi)[0])) == 1  # the solved Q moves on
    assert int(np.argmax(np.asarray(short.pi)[0])) == 0  # a one-step planner stays for the +1
    opt = make_params(t, None, dataclasses.replace(base, horizon=2, leaf="optimal"))
    np.testing.assert_allclose(np.asarray(opt.Q), np.asarray(inf.Q), rtol=1e-3, atol=1e-3)
    with pytest.raises(ValueError, match="horizon"):
        HumanConfig(horizon=-1)
    with pytest.raises(ValueError, match="leaf"):
        HumanConfig(horizon=3, leaf="rollout")


def test_executed_action_probs_moves_warn_to_idle_where_the_sampler_does():
    from fabric_jax.humans.model import MC_SAMPLER_RULES, WARN_AS_IDLE_STATES, executed_action_probs

    pi = jnp.full((12, 5), 0.2)
    ex = np.asarray(executed_action_probs(pi, MC_SAMPLER_RULES))
    np.testing.assert_allclose(ex.sum(-1), 1.0, atol=1e-6)
    for s in range(12):
        want_warn = 0.0 if s in WARN_AS_IDLE_STATES else 0.2
        assert ex[s, a_("warnRobot")] == pytest.approx(want_warn)
        assert ex[s, a_("idle")] == pytest.approx(0.4 if s in WARN_AS_IDLE_STATES else 0.2)
    np.testing.assert_array_equal(np.asarray(executed_action_probs(pi, Rules())), np.asarray(pi))


def test_a_human_with_action_counts_acts_on_them_where_they_are_many_and_on_its_plan_where_there_are_none():
    import dataclasses

    from fabric_jax.humans.model import observed_action_probs

    counts = np.zeros((12, 5), np.float32)
    counts[0] = (0, 0, 0, 1000, 0)  # state 0: the log shows walkAway only
    t = _tiny_table_type(action_counts=jnp.asarray(counts))
    base = HumanConfig(temperature=1.0, epsilon=0.0, fatigue=False, annoyance=False)
    planned = np.asarray(make_params(t, None, base).pi)  # no action_prior: the counts are not read
    logged = np.asarray(make_params(t, None, dataclasses.replace(base, action_prior=2.0)).pi)
    assert planned[0, 3] < 0.5 and logged[0, 3] == pytest.approx((1000 + 2 * planned[0, 3]) / 1002, rel=1e-5)
    np.testing.assert_allclose(logged[1:], planned[1:], rtol=1e-6)  # no counts: the plan
    np.testing.assert_allclose(logged.sum(-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(observed_action_probs(jnp.asarray(planned), counts, 2.0)), logged,
                               rtol=1e-6)
    with pytest.raises(ValueError, match="action_prior"):
        HumanConfig(action_prior=0.0)
    with pytest.raises(ValueError, match="needs belief_weight 0"):
        HumanConfig(rules=M.MC_SAMPLER_RULES, belief_weight=0.3, action_prior=2.0)
