"""fabric_jax.online: the deployed runtime (numpy) equals the offline code (jax) on the online formulas,
jit/vmap equal per-element eager calls, and EI beats random selection when observations inform."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax import online
from fabric_jax.abps.observation_model import ObservationModel
from fabric_jax.abps.performance import gaussian_model
from fabric_jax.abps.selection import SelectionConfig, policy_scores, select_policy
from fabric_jax.abps.type_belief import type_belief_update as offline_tbu
from fabric_jax.artifacts.export import ModelTables
from fabric_jax.models.pomdp import POMDP
from fabric_jax.runtime import core
from fabric_jax.solvers.belief import belief_update as offline_bu
from fabric_jax.solvers.policy import Policy, policy_action

S, A, Z = 6, 3, 5


def _stoch(rng, shape, sparsity):
    x = rng.gamma(1.0, size=shape) * (rng.random(shape) > sparsity)
    x[..., 0] += (x.sum(-1) == 0)  # no empty row
    return x / x.sum(-1, keepdims=True)


def _models(seed):
    """The same random model as runtime tables (float64) and an offline POMDP (float32).

    O is sparse, action 1 is deterministic (a permutation, each state names itself by one
    observation), and observation 4 is impossible under action 2 from every state, so a random
    observation stream hits both zero-probability recoveries."""
    rng = np.random.default_rng(seed)
    T = _stoch(rng, (A, S, S), 0.6)
    O = _stoch(rng, (A, S, Z), 0.6)
    T[1] = np.eye(S)[rng.permutation(S)]
    O[1] = np.eye(Z)[np.arange(S) % Z]
    O[2, :, 4] = 0.0
    O[2, :, 0] += 1.0 - O[2].sum(-1)
    R = rng.normal(size=(A, S, S))
    b0 = _stoch(rng, (S,), 0.0)
    tables = ModelTables(T=T, O=O, R=R, gamma=np.float64(0.95), b0=b0)
    pomdp = POMDP(*(jnp.asarray(x, jnp.float32) for x in (T, O, R, 0.95, b0)))
    return tables, pomdp


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_runtime_belief_stream_equals_offline_filter_with_recoveries(seed):
    tables, pomdp = _models(seed)
    rng = np.random.default_rng(100 + seed)
    b_rt = tables.b0.copy()
    b_off = jnp.asarray(tables.b0, jnp.float32)
    kinds = {"bayes": 0, "smoothed": 0, "ignored": 0}
    for step in range(30):
        a, z = int(rng.integers(A)), int(rng.integers(Z))  # observations drawn blindly: many impossible
        p_true = float((b_rt @ tables.T[a]) @ tables.O[a, :, z])
        nb, p, rec = core.belief_update(tables, b_rt, a, z)
        off = offline_bu(pomdp, b_off, a, z)
        assert rec == bool(off.recovered), f"step {step}: recovered {rec} vs offline {bool(off.recovered)}"
        assert rec == (p_true == 0.0)
        np.testing.assert_allclose(nb, np.asarray(off.belief), atol=2e-5, err_msg=f"step {step}")
        np.testing.assert_allclose(p, float(off.prob_obs), rtol=1e-4, atol=1e-7)
        if not rec:
            kinds["bayes"] += 1
        elif tables.O[a, :, z].sum() > 0:
            kinds["smoothed"] += 1
            # the smoothed posterior sits on the states that explain z
            assert nb[tables.O[a, :, z] == 0].sum() < 1e-4
        else:
            kinds["ignored"] += 1
            np.testing.assert_allclose(nb, b_rt @ tables.T[a], atol=1e-12)
        b_rt, b_off = nb, off.belief
    assert min(kinds.values()) > 0, kinds  # the stream exercised every branch


def test_zero_probability_observation_moves_to_the_states_that_explain_it():
    # the case: the runtime used to keep the prediction [1, 0, 0]
    T = np.broadcast_to(np.eye(3), (1, 3, 3)).copy()
    O = np.array([[[1.0, 0.0], [0.0, 1.0], [0.0, 0.5]]])
    O[0, 2, 0] = 0.5
    tables = ModelTables(T=T, O=O, R=np.zeros_like(T), gamma=np.float64(0.9), b0=np.full(3, 1 / 3))
    nb, p, rec = core.belief_update(tables, np.array([1.0, 0.0, 0.0]), 0, 1)
    assert rec and p == 0.0
    np.testing.assert_allclose(nb, [0.0, 2 / 3, 1 / 3], atol=1e-5)
    off = offline_bu(POMDP(*(jnp.asarray(x, jnp.float32) for x in (T, O, T * 0, 0.9, tables.b0))),
                     jnp.array([1.0, 0.0, 0.0]), 0, 1)
    np.testing.assert_allclose(nb, np.asarray(off.belief), atol=1e-5)


@pytest.mark.parametrize("bad", [np.zeros(S), np.full(S, np.nan), -np.ones(S), np.r_[np.inf, np.zeros(S - 1)]])
def test_unusable_belief_falls_back_to_b0_like_the_offline_filter(bad):
    tables, pomdp = _models(3)
    nb, _, rec = core.belief_update(tables, bad, 0, 1)
    ref, _, _ = core.belief_update(tables, tables.b0, 0, 1)
    off = offline_bu(pomdp, jnp.asarray(bad, jnp.float32), 0, 1)
    assert rec and bool(off.recovered)
    np.testing.assert_allclose(nb, ref, atol=1e-12)
    np.testing.assert_allclose(nb, np.asarray(off.belief), atol=2e-5)


def test_log_belief_update_is_the_same_on_numpy_and_jax_including_recoveries():
    from fabric_jax.solvers.belief import log_belief_update

    tables, pomdp = _models(8)
    rng = np.random.default_rng(8)
    aa, zz = (x.ravel() for x in np.meshgrid(np.arange(A), np.arange(Z), indexing="ij"))  # every (a, z)
    offline = jax.jit(jax.vmap(lambda lb, a, z: log_belief_update(pomdp, lb, a, z), in_axes=(None, 0, 0)))
    n_rec = 0
    for trial in range(6):
        with np.errstate(divide="ignore"):
            lb = np.log(rng.dirichlet(np.ones(S)) * (rng.random(S) > 0.5))  # some states ruled out
        if trial == 0:
            lb[:] = -np.inf  # unusable: log b0
        lp_np, lz_np, rec_np = online.log_belief_update(tables.T, tables.O, tables.b0, lb, aa, zz, xp=np)
        off = offline(jnp.asarray(lb, jnp.float32), jnp.asarray(aa), jnp.asarray(zz))
        np.testing.assert_array_equal(rec_np, np.asarray(off.recovered), err_msg=f"trial {trial}")
        np.testing.assert_allclose(np.exp(lp_np), np.exp(np.asarray(off.log_belief)), atol=2e-5)
        np.testing.assert_array_equal(np.isfinite(lz_np), np.isfinite(np.asarray(off.log_prob_obs)))
        n_rec += int(rec_np.sum())
    assert n_rec > A * Z  # the unusable trial alone recovers A*Z times; impossible observations add more


def test_runtime_policy_lookup_equals_offline_policy_action():
    rng = np.random.default_rng(4)
    K = 30
    alphas, actions = rng.normal(size=(K, S)), rng.integers(0, A, K)
    valid = rng.random(K) > 0.3
    pol = Policy(jnp.asarray(alphas, jnp.float32), jnp.asarray(actions, jnp.int32), jnp.asarray(valid),
                 0.0, 0.0, 0, True)
    beliefs = rng.dirichlet(np.ones(S), 200)
    offline = np.asarray(policy_action(pol, jnp.asarray(beliefs, jnp.float32)))
    vals = np.where(valid, beliefs @ alphas.T, -np.inf)
    top2 = np.sort(vals, -1)[:, -2:]
    clear = top2[:, 1] - top2[:, 0] > 1e-4  # float32 vs float64 may only differ on near-ties
    ours = np.array([core.policy_lookup(alphas, actions, valid, b)[0] for b in beliefs])
    assert clear.sum() > 150
    np.testing.assert_array_equal(ours[clear], offline[clear])
    assert all(valid[core.policy_lookup(alphas, actions, valid, b)[2]] for b in beliefs[:20])


def _abps(seed, n_types=6, n_pol=4, n_codes=8):
    rng = np.random.default_rng(seed)
    mu = rng.normal(size=(n_types, n_pol)) * 3
    sigma = rng.uniform(0.3, 2.0, size=(n_types, n_pol))
    with np.errstate(divide="ignore"):
        lp = np.log(_stoch(rng, (n_pol, n_types, n_codes), 0.4))  # -inf entries: impossible codes
    return mu, sigma, lp


@pytest.mark.parametrize("seed", [0, 1])
def test_runtime_selection_scores_equal_offline_policy_scores(seed):
    mu, sigma, _ = _abps(seed)
    pm = gaussian_model(mu, sigma, sigma_floor=1e-6)
    rng = np.random.default_rng(seed)
    for belief in [rng.dirichlet(np.ones(mu.shape[0])), np.eye(mu.shape[0])[2]]:
        for method in ("ei", "pi", "greedy", "ucb"):
            cfg = SelectionConfig(ucb_c=0.7, pi_margin=0.4)
            ref = np.asarray(policy_scores(method, None, jnp.asarray(belief), pm, config=cfg))
            ours = core.selection_scores(method, belief, mu, sigma, ucb_c=0.7, pi_margin=0.4)
            np.testing.assert_allclose(ours, ref, rtol=2e-5, atol=2e-6, err_msg=method)
    # thompson: the same drawn type gives the same scores on both namespaces
    for tau in range(mu.shape[0]):
        np.testing.assert_allclose(
            online.selection_scores("thompson", belief, mu, sigma, tau=tau, xp=np),
            np.asarray(online.selection_scores("thompson", jnp.asarray(belief, jnp.float32), jnp.asarray(mu, jnp.float32),
                                               jnp.asarray(sigma, jnp.float32), tau=tau, xp=jnp)), rtol=1e-6)


def test_normal_cdf_is_one_function_on_both_namespaces():
    x = np.array([-30.0, -8.0, -1.5, -1e-3, 0.0, 0.7, 3.0, 9.0])
    np_v = online.normal_cdf(x, xp=np)
    jx_v = np.asarray(online.normal_cdf(jnp.asarray(x, jnp.float32), xp=jnp))
    from scipy.special import ndtr

    np.testing.assert_allclose(np_v, ndtr(x), rtol=1e-12, atol=0)  # both tails in double precision
    np.testing.assert_allclose(jx_v, ndtr(x), rtol=1e-5, atol=1e-30)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_runtime_type_belief_equals_offline_including_recoveries(seed):
    mu, sigma, lp = _abps(seed)
    om = ObservationModel(jnp.asarray(lp, jnp.float32))
    rng = np.random.default_rng(seed)
    seen = set()
    for trial in range(12):
        codes = rng.integers(0, lp.shape[2], 20)
        mask = np.arange(20) < rng.integers(0, 21)  # task lengths 0..20, one compile
        pol = int(rng.integers(lp.shape[0]))
        with np.errstate(divide="ignore"):
            log_b = np.log(_stoch(rng, (lp.shape[1],), 0.5))  # some types excluded
        h = [0.0, 0.05, 1.0][trial % 3]
        ours, rec = core.type_belief_update(lp, log_b, pol, codes[mask], hazard=h)
        theirs, info = offline_tbu(om, jnp.asarray(log_b, jnp.float32), pol, jnp.asarray(codes, jnp.int32),
                                   jnp.asarray(mask), hazard=h)
        assert rec == int(info.recovery), f"trial {trial}"
        np.testing.assert_allclose(np.exp(ours), np.exp(np.asarray(theirs)), atol=1e-5, err_msg=f"trial {trial}")
        seen.add(rec)
    assert 0 in seen and len(seen) > 1, seen
    # the two collapse recoveries, by construction: 1 policy, 2 types, 2 codes
    with np.errstate(divide="ignore"):
        lp2 = np.log(np.array([[[1.0, 0.0], [0.0, 1.0]]]))
        om2 = ObservationModel(jnp.asarray(lp2, jnp.float32))
        for log_b, codes, want in [(np.log([1.0, 0.0]), [1], 1), (np.log([0.5, 0.5]), [0, 1], 2)]:
            ours, rec = core.type_belief_update(lp2, log_b, 0, codes)
            theirs, info = offline_tbu(om2, jnp.asarray(log_b, jnp.float32), 0, jnp.asarray(codes, jnp.int32))
            assert rec == int(info.recovery) == want
            np.testing.assert_allclose(np.exp(ours), np.exp(np.asarray(theirs)), atol=1e-6)


def test_runtime_hazard_equals_offline():
    from fabric_jax.abps.type_belief import apply_hazard

    lb = np.log(np.array([0.7, 0.2, 0.1, 0.0]) + 1e-300)
    for h in (0.0, 0.1, 1.0):
        np.testing.assert_allclose(np.exp(core.apply_hazard(lb, h)), np.exp(np.asarray(apply_hazard(lb, h))),
                                   atol=1e-6)
    np.testing.assert_allclose(np.exp(core.apply_hazard(lb, 1.0)), 0.25, atol=1e-12)


# --------------------------------------------------------------------------- jit / vmap vs eager


def test_selection_scores_under_jit_vmap_equal_eager_calls():
    mu, sigma, _ = _abps(5)
    pm = gaussian_model(mu, sigma)
    n = 3
    rng = np.random.default_rng(5)
    beliefs = jnp.asarray(rng.dirichlet(np.ones(mu.shape[0]), n), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    cfgs = SelectionConfig(fixed_policy=jnp.arange(n) % mu.shape[1], true_type=jnp.arange(n) % mu.shape[0],
                           ucb_c=jnp.linspace(0.0, 2.0, n), pi_margin=jnp.linspace(0.0, 1.0, n))
    for method in ("ei", "pi", "greedy", "ucb", "thompson", "random", "fixed", "oracle"):
        batched = jax.jit(jax.vmap(lambda k, b, c: policy_scores(method, k, b, pm, config=c)))(keys, beliefs, cfgs)
        picks = jax.jit(jax.vmap(lambda k, b, c: select_policy(method, k, b, pm, config=c)))(keys, beliefs, cfgs)
        for i in range(n):
            cfg = jax.tree_util.tree_map(lambda x: x[i], cfgs)
            eager = policy_scores(method, keys[i], beliefs[i], pm, config=cfg)
            np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(eager), rtol=1e-6, atol=1e-6, err_msg=method)
            assert int(picks[i]) == int(select_policy(method, keys[i], beliefs[i], pm, config=cfg)), method


def test_type_belief_update_under_jit_vmap_equals_eager_calls():
    _, _, lp = _abps(6)
    om = ObservationModel(jnp.asarray(lp, jnp.float32))
    n, L = 6, 15
    rng = np.random.default_rng(6)
    with np.errstate(divide="ignore"):
        log_b = jnp.asarray(np.log(_stoch(rng, (n, lp.shape[1]), 0.4)), jnp.float32)
    codes = jnp.asarray(rng.integers(0, lp.shape[2], (n, L)), jnp.int32)
    mask = jnp.asarray(rng.random((n, L)) > 0.2)
    pols = jnp.asarray(rng.integers(0, lp.shape[0], (n, L)), jnp.int32)  # within-task switching
    hz = jnp.linspace(0.0, 0.5, n)
    out, info = jax.jit(jax.vmap(lambda b, p, c, m, h: offline_tbu(om, b, p, c, m, h)))(log_b, pols, codes, mask, hz)
    for i in range(n):
        e_out, e_info = offline_tbu(om, log_b[i], pols[i], codes[i], mask[i], hz[i])
        np.testing.assert_allclose(np.asarray(out[i]), np.asarray(e_out), atol=1e-6)
        assert int(info.recovery[i]) == int(e_info.recovery) and int(info.n_steps[i]) == int(e_info.n_steps)


def test_belief_update_under_jit_vmap_equals_eager_calls():
    _, pomdp = _models(7)
    rng = np.random.default_rng(7)
    b = jnp.asarray(rng.dirichlet(np.ones(S), 8), jnp.float32)
    a = jnp.asarray(rng.integers(0, A, 8), jnp.int32)
    z = jnp.asarray(rng.integers(0, Z, 8), jnp.int32)
    batched = jax.jit(jax.vmap(lambda b, a, z: offline_bu(pomdp, b, a, z)))(b, a, z)
    for i in range(8):
        e = offline_bu(pomdp, b[i], a[i], z[i])
        np.testing.assert_allclose(np.asarray(batched.belief[i]), np.asarray(e.belief), atol=1e-6)
        assert bool(batched.recovered[i]) == bool(e.recovered)


# --------------------------------------------------------------------------- selection quality


def test_ei_beats_random_selection_with_an_informative_observation_model():
    """n types, policy p is right for type p (utility 1, else 0); each type emits its own code with
    probability 0.7 under every policy. EI should find the right policy within a task or two."""
    n, L, n_tasks, n_seeds = 4, 5, 12, 16
    mu = np.eye(n)
    pm = gaussian_model(mu, np.full((n, n), 0.3))
    emit = np.full((n, n), 0.3 / (n - 1))
    np.fill_diagonal(emit, 0.7)
    om = ObservationModel(jnp.asarray(np.log(np.broadcast_to(emit, (n, n, n))), jnp.float32))

    def run(method, key, true_type):
        def task(lb, k):
            k1, k2 = jax.random.split(k)
            pol = select_policy(method, k1, jnp.exp(lb), pm)
            codes = jax.random.categorical(k2, om.log_probs[pol, true_type], shape=(L,))
            lb, _ = offline_tbu(om, lb, pol, codes)
            return lb, 1.0 - pm.mu[true_type, pol]

        _, regret = jax.lax.scan(task, jnp.full((n,), -np.log(n), jnp.float32), jax.random.split(key, n_tasks))
        return regret.sum()

    keys = jax.random.split(jax.random.PRNGKey(3), n_seeds)
    truth = jnp.arange(n_seeds) % n
    regret = {m: float(jax.jit(jax.vmap(lambda k, t: run(m, k, t)))(keys, truth).mean()) for m in ("ei", "random")}
    assert regret["random"] > 0.5 * (n - 1) / n * n_tasks  # random pays ~0.75 per task
    assert regret["ei"] < 0.3 * regret["random"], regret


def test_online_module_imports_without_jax():
    code = "import sys, fabric_jax.online, fabric_jax.runtime.core; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
