"""Online lookahead: exact against a float64 expectimax reference, iterative deepening under a budget,
and on simulated A-POMDP episodes never worse than the offline policy it starts from (beyond noise)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.models.io import load_model
from fabric_jax.solvers.lookahead import (
    Lookahead,
    lookahead_q,
    lookahead_value,
    make_tables,
    prune_alphas,
    simulate_controller,
)
from fabric_jax.solvers.pbvi import PBVIConfig, blind_alphas, fib_bound, solve_pomdp
from fabric_jax.solvers.policy import Policy, policy_action, policy_value


@pytest.fixture(scope="module")
def apomdp(reference_dir):
    return load_model(reference_dir / "robot_models" / "user_study" / "exp1_proactive.pomdpx")


@pytest.fixture(scope="module")
def tiger(bench_dir):
    return load_model(bench_dir / "Tiger.pomdp")


@pytest.fixture(scope="module")
def offline(apomdp):
    """The offline policy the lookahead starts from: a (not fully converged) PBVI solve."""
    return solve_pomdp(apomdp, PBVIConfig(n_beliefs=64, max_iter=80), jax.random.PRNGKey(0))


def _blind_policy(model):
    T = jnp.asarray(model.T, jnp.float32)
    r = jnp.sum(T * jnp.asarray(model.R, jnp.float32), axis=-1)
    al = blind_alphas(T, r, jnp.float32(model.gamma))
    A = model.n_actions
    return Policy(al, jnp.arange(A, dtype=jnp.int32), jnp.ones(A, bool), jnp.float32(0), jnp.float32(0),
                  jnp.int32(0), jnp.bool_(False))


def _reference_q(model, alphas, b, depth, eps):
    """Textbook expectimax in float64 with normalised beliefs and explicit P(z|b,a)."""
    T, O, R, g = (np.asarray(x, np.float64) for x in (model.T, model.O, model.R, model.gamma))
    r = np.sum(T * R, axis=-1)
    al = np.asarray(alphas, np.float64)

    def V(b, d):
        return float(np.max(al @ b)) if d == 0 else float(np.max(Q(b, d)))

    def Q(b, d):
        q = np.zeros(T.shape[0])
        for a in range(T.shape[0]):
            pred = b @ T[a]
            tot = 0.0
            for z in range(O.shape[2]):
                post = pred * O[a, :, z]
                pz = post.sum()
                if pz > eps:
                    tot += pz * V(post / pz, d - 1)
            q[a] = r[a] @ b + g * tot
        return q

    return Q(np.asarray(b, np.float64), depth)


def _random_beliefs(rng, n, S):
    b = rng.dirichlet(np.full(S, 0.3), size=n)
    return b.astype(np.float32)


def test_q_values_match_float64_expectimax(apomdp, tiger, offline):
    rng = np.random.default_rng(0)
    tab = make_tables(apomdp, offline, eps=1e-3)
    al = np.asarray(tab.alphas)[np.asarray(tab.valid)]
    scale = float(np.max(np.abs(al)))
    q_fn = jax.jit(lookahead_q, static_argnums=2)
    beliefs = [np.asarray(apomdp.b0, np.float32), *_random_beliefs(rng, 2, apomdp.n_states)]
    for i, b in enumerate(beliefs):
        for depth in (1, 2) if i < 2 else (1,):  # the Python reference is slow at depth 2
            got = np.asarray(q_fn(tab, jnp.asarray(b), depth))
            want = _reference_q(apomdp, al, b, depth, eps=1e-3)
            np.testing.assert_allclose(got, want, atol=2e-5 * scale, rtol=0)
    # depth 3 (computed one root action at a time) on Tiger, with its blind policy at the leaves
    bp = _blind_policy(tiger)
    ttab = make_tables(tiger, bp, eps=0.0)
    for b in ([0.5, 0.5], [0.9, 0.1]):
        got = np.asarray(lookahead_q(ttab, jnp.asarray(b, jnp.float32), 3))
        want = _reference_q(tiger, np.asarray(bp.alphas), b, 3, eps=0.0)
        np.testing.assert_allclose(got, want, atol=1e-3, rtol=1e-5)


def test_depth_zero_is_the_offline_policy(apomdp, offline):
    tab = make_tables(apomdp, offline)
    bs = _random_beliefs(np.random.default_rng(1), 16, apomdp.n_states)
    for b in bs:
        a, v = lookahead_value(tab, jnp.asarray(b), 0)
        assert float(v) == pytest.approx(float(policy_value(offline, jnp.asarray(b))), abs=1e-3)
        # pruning may swap vectors only at exact ties: the chosen vector must attain the same value
        assert int(a) == int(policy_action(offline, jnp.asarray(b))) or float(v) == pytest.approx(
            float(jnp.max(jnp.where((offline.actions == a) & offline.valid, offline.alphas @ b, -1e30))), abs=1e-3)


def test_deeper_search_value_never_below_leaf_value_for_uniformly_improvable_leaves(apomdp):
    # Blind vectors are their own backups (alpha_a = r_a + gamma T_a alpha_a), so V_L <= H V_L everywhere and the
    # depth-d value H^d V_L is monotone in d. (The PBVI solve's set is not uniformly improvable: a belief slot's
    # vector is replaced by a backup better at that belief only; at random beliefs its V_2 falls up to ~0.05 below
    # V_1, so monotonicity is checked where it is guaranteed.)
    tab = make_tables(apomdp, _blind_policy(apomdp))
    fn = jax.jit(lambda b: jnp.stack([lookahead_value(tab, b, d)[1] for d in (0, 1, 2)]))
    for b in _random_beliefs(np.random.default_rng(2), 8, apomdp.n_states):
        vals = [float(v) for v in fn(jnp.asarray(b))]
        assert vals[0] <= vals[1] + 1e-3 and vals[1] <= vals[2] + 1e-3, vals
        assert vals[2] > vals[0] + 1e-2, vals  # the search adds value over the blind leaves here


def test_deeper_search_value_stays_below_the_fast_informed_upper_bound(apomdp, offline):
    # V_L <= V* and H is monotone, so H^d V_L <= V* <= V_FIB at every belief and depth.
    tab = make_tables(apomdp, offline)
    T = jnp.asarray(apomdp.T, jnp.float32)
    r = jnp.sum(T * jnp.asarray(apomdp.R, jnp.float32), axis=-1)
    q_fib = np.asarray(fib_bound(T, jnp.asarray(apomdp.O, jnp.float32), r, jnp.float32(apomdp.gamma))[0])
    fn = jax.jit(lambda b: jnp.stack([lookahead_value(tab, b, d)[1] for d in (0, 1, 2)]))
    for b in _random_beliefs(np.random.default_rng(2), 8, apomdp.n_states):
        vals = np.asarray(fn(jnp.asarray(b)))
        assert np.all(vals <= np.max(q_fib @ b) + 1e-3), (vals, np.max(q_fib @ b))


def test_prune_keeps_the_upper_envelope():
    rng = np.random.default_rng(3)
    al = rng.normal(size=(40, 5))
    al[3, 0] = 10.0  # best at the first corner: never dominated
    al[7] = al[3]  # duplicate
    al[8] = al[3] - 0.5  # dominated
    valid = np.ones(40, bool)
    valid[10] = False
    kept, acts = prune_alphas(al, np.arange(40), valid)
    assert 3 in acts and 7 not in acts and 8 not in acts and 10 not in acts
    bs = rng.dirichlet(np.ones(5), size=500)
    full = np.max(np.where(valid[None], bs @ al.T, -np.inf), axis=1)
    np.testing.assert_allclose(np.max(bs @ kept.T, axis=1), full, rtol=0, atol=1e-12)


@pytest.fixture(scope="module")
def searcher(apomdp, offline):
    return Lookahead(apomdp, offline, max_depth=2, budget_s=10.0, warmup_runs=1)


def test_decide_deepens_to_max_depth_with_a_generous_budget(searcher, apomdp, offline):
    d = searcher.decide(apomdp.b0)
    assert d.depth == 2 and d.q.shape == (apomdp.n_actions,)
    tab = make_tables(apomdp, offline)
    a, v = lookahead_value(tab, jnp.asarray(apomdp.b0, jnp.float32), 2)
    assert d.action == int(a) and d.value == pytest.approx(float(v), rel=1e-5)
    assert d.value == pytest.approx(float(np.max(d.q)))


def test_decide_stops_at_min_depth_when_budget_is_exhausted(searcher, apomdp, offline):
    b = _random_beliefs(np.random.default_rng(4), 1, apomdp.n_states)[0]
    d = searcher.decide(b, budget_s=1e-12)
    assert d.depth == searcher.min_depth == 1
    fast = Lookahead(apomdp, offline, max_depth=2, min_depth=0, budget_s=1e-12, warmup_runs=1)
    d0 = fast.decide(b)
    assert d0.depth == 0 and d0.action == int(policy_action(offline, jnp.asarray(b / b.sum())))


def test_decide_refuses_bad_beliefs_and_settings(searcher, apomdp, offline):
    S = searcher.n_states
    with pytest.raises(ValueError, match="shape"):
        searcher.decide(np.ones(S + 1) / (S + 1))
    with pytest.raises(ValueError, match="negative or non-finite"):
        searcher.decide(np.r_[-0.5, 1.5, np.zeros(S - 2)])
    with pytest.raises(ValueError, match="sums to 0"):
        searcher.decide(np.zeros(S))
    with pytest.raises(ValueError, match="budget_s"):
        Lookahead(apomdp, offline, budget_s=0.0)
    with pytest.raises(ValueError, match="min_depth"):
        Lookahead(apomdp, offline, max_depth=1, min_depth=2)


def test_set_policy_switches_the_leaf_values(apomdp, offline):
    blind = _blind_policy(apomdp)
    la = Lookahead(apomdp, blind, max_depth=1, budget_s=10.0, capacity=int(offline.alphas.shape[0]), warmup_runs=1)
    before = la.decide(apomdp.b0).value
    la.set_policy(apomdp, offline)
    after = la.decide(apomdp.b0).value
    want = float(lookahead_value(make_tables(apomdp, offline), jnp.asarray(apomdp.b0, jnp.float32), 1)[1])
    assert after == pytest.approx(want, rel=1e-5) and after > before


def _returns(key, model, decide, n, horizon):
    return np.asarray(jax.jit(lambda k: simulate_controller(k, model, decide, n, horizon))(key))


def test_lookahead_never_worse_than_offline_policy_on_simulated_episodes(apomdp, offline):
    tab = make_tables(apomdp, offline)
    key = jax.random.PRNGKey(7)
    n, horizon = 150, 50
    base = _returns(key, apomdp, lambda b: policy_action(offline, b), n, horizon)
    for depth in (1, 2):
        got = _returns(key, apomdp, lambda b, d=depth: jnp.argmax(lookahead_q(tab, b, d)), n, horizon)
        diff = got - base  # common random numbers: paired episodes
        se = diff.std(ddof=1) / np.sqrt(n)
        assert diff.mean() >= -3.0 * se - 1e-6, (depth, diff.mean(), se)


def test_lookahead_improves_a_weak_offline_policy(apomdp):
    # The same comparison can fail the other way: over blind-policy leaves, even depth 1 is far better.
    blind = _blind_policy(apomdp)
    tab = make_tables(apomdp, blind)
    key = jax.random.PRNGKey(8)
    n, horizon = 100, 60
    base = _returns(key, apomdp, lambda b: policy_action(blind, b), n, horizon)
    got = _returns(key, apomdp, lambda b: jnp.argmax(lookahead_q(tab, b, 1)), n, horizon)
    diff = got - base
    assert diff.mean() > 3.0 * diff.std(ddof=1) / np.sqrt(n)
