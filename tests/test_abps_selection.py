"""ABPS policy selection heuristics, within-task switching and regret on hand-built cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from fabric_jax.abps.observation_model import ObservationModel
from fabric_jax.abps.performance import fit_performance, gaussian_model
from fabric_jax.abps.regret import oracle_policy, regret, regret_from_rollouts
from fabric_jax.abps.selection import (
    METHODS,
    SelectionConfig,
    policy_scores,
    select_policy,
    update_and_select_within_task,
)
from fabric_jax.abps.type_belief import uniform_log_belief

KEY = jax.random.key(0)

# 3 types x 3 policies. policy 0: safe (1 on every type); policy 1: gamble (bad on type 0,
# better than safe on types 1, 2); policy 2: mediocre but very uncertain.
MU = np.array([[1.0, -1.0, 0.2], [1.0, 1.4, 0.2], [1.0, 1.4, 0.2]])
SG = np.array([[0.1, 0.1, 3.0], [0.1, 0.1, 3.0], [0.1, 0.1, 3.0]])
PM = gaussian_model(MU, SG)
UNIFORM = jnp.full(3, 1 / 3)


def _ei_ref(b, mu, sg):
    ub = (b @ mu).max()
    return b @ (1 - norm.cdf(ub, mu, sg))


def test_certain_belief_makes_ei_pick_that_types_best_policy():
    mu = np.random.default_rng(0).normal(size=(5, 7))
    sg = np.random.default_rng(1).uniform(0.2, 2.0, size=(5, 7))
    pm = gaussian_model(mu, sg)
    for t in range(5):
        b = jnp.eye(5)[t]
        assert int(select_policy("ei", KEY, b, pm)) == int(np.argmax(mu[t]))
        assert int(select_policy("greedy", KEY, b, pm)) == int(np.argmax(mu[t]))


def test_ei_is_the_belief_weighted_probability_of_beating_u_beta():
    s = np.asarray(policy_scores("ei", KEY, UNIFORM, PM))
    np.testing.assert_allclose(s, _ei_ref(np.full(3, 1 / 3), MU, SG), atol=1e-5)
    # greedy keeps the safe policy (EU 1.0 vs 0.6); EI takes the gamble that beats U^beta on 2 of 3 types
    assert int(select_policy("greedy", KEY, UNIFORM, PM)) == 0
    assert int(select_policy("ei", KEY, UNIFORM, PM)) == 1
    assert s[0] == pytest.approx(0.5, abs=1e-5) and s[1] == pytest.approx(2 / 3, abs=1e-4)


def test_pi_with_a_raised_target_prefers_the_uncertain_policy():
    cfg = SelectionConfig(pi_margin=0.5)
    s = np.asarray(policy_scores("pi", KEY, UNIFORM, PM, config=cfg))
    ub = (np.full(3, 1 / 3) @ MU).max()
    target = ub + 0.5 * ((MU + SG).max() - ub)
    np.testing.assert_allclose(s, np.full(3, 1 / 3) @ (1 - norm.cdf(target, MU, SG)), atol=1e-5)
    assert int(select_policy("pi", KEY, UNIFORM, PM, config=cfg)) == 2
    # a zero margin is EI
    np.testing.assert_allclose(
        np.asarray(policy_scores("pi", KEY, UNIFORM, PM, config=SelectionConfig(pi_margin=0.0))),
        np.asarray(policy_scores("ei", KEY, UNIFORM, PM)), atol=1e-6)


def test_ucb_adds_the_belief_mixture_std():
    assert int(select_policy("ucb", KEY, UNIFORM, PM, config=SelectionConfig(ucb_c=0.0))) == 0
    assert int(select_policy("ucb", KEY, UNIFORM, PM, config=SelectionConfig(ucb_c=2.0))) == 2
    s = np.asarray(policy_scores("ucb", KEY, UNIFORM, PM, config=SelectionConfig(ucb_c=1.0)))
    b = np.full(3, 1 / 3)
    m1 = b @ MU
    sd = np.sqrt(b @ (SG**2 + MU**2) - m1**2)
    np.testing.assert_allclose(s, m1 + sd, atol=1e-5)


def test_thompson_samples_a_type_from_the_belief():
    b = jnp.array([0.25, 0.75, 0.0])
    keys = jax.random.split(jax.random.key(1), 4000)
    picks = np.asarray(jax.jit(jax.vmap(lambda k: select_policy("thompson", k, b, PM)))(keys))
    assert set(np.unique(picks)) <= {0, 1}
    assert (picks == 0).mean() == pytest.approx(0.25, abs=0.03)


def test_random_covers_the_library_uniformly_and_fixed_and_oracle_ignore_the_belief():
    keys = jax.random.split(jax.random.key(2), 3000)
    picks = np.asarray(jax.vmap(lambda k: select_policy("random", k, UNIFORM, PM))(keys))
    np.testing.assert_allclose(np.bincount(picks, minlength=3) / 3000, 1 / 3, atol=0.04)
    for b in (UNIFORM, jnp.eye(3)[0]):
        assert int(select_policy("fixed", KEY, b, PM, config=SelectionConfig(fixed_policy=2))) == 2
        assert int(select_policy("oracle", KEY, b, PM, config=SelectionConfig(true_type=0))) == 0
        assert int(select_policy("oracle", KEY, b, PM, config=SelectionConfig(true_type=2))) == 1


def test_every_method_jits_and_vmaps_over_seeds_and_beliefs():
    beliefs = jax.random.dirichlet(jax.random.key(3), jnp.ones(3), (8,))
    keys = jax.random.split(jax.random.key(4), 8)
    cfg = SelectionConfig(true_type=1, fixed_policy=1)
    for m in METHODS:
        f = jax.jit(jax.vmap(lambda k, b, m=m: select_policy(m, k, b, PM, 0, cfg)))
        out = np.asarray(f(keys, beliefs))
        assert out.shape == (8,) and out.dtype == np.int32 and np.all((out >= 0) & (out < 3))


def test_ecdf_model_drives_ei_too():
    rng = np.random.default_rng(5)
    u = np.asarray(MU.T)[:, :, None] + 0.05 * rng.normal(size=(3, 3, 200))  # [policies, types, tasks]
    pm = fit_performance(u.astype(np.float32), "ecdf")
    assert int(select_policy("ei", KEY, UNIFORM, pm)) == 1
    assert int(select_policy("greedy", KEY, UNIFORM, pm)) == 0


def test_bad_selection_inputs_are_refused():
    with pytest.raises(ValueError, match="unknown method 'bandit'"):
        select_policy("bandit", KEY, UNIFORM, PM)
    with pytest.raises(ValueError, match=r"config.true_type=-1 must name one of the 3 types"):
        select_policy("oracle", KEY, UNIFORM, PM)
    with pytest.raises(ValueError, match="fixed_policy=5 outside the 3 policies"):
        select_policy("fixed", KEY, UNIFORM, PM, config=SelectionConfig(fixed_policy=5))
    with pytest.raises(ValueError, match=r"belief has shape \(4,\), the performance model has 3 types"):
        select_policy("ei", KEY, jnp.full(4, 0.25), PM)


def _switch_models():
    # 2 policies, 2 types, 2 codes; type 0 emits code 0, type 1 emits code 1 (80 %)
    lp = np.log(np.array([[[0.8, 0.2], [0.2, 0.8]]] * 2))
    om = ObservationModel(jnp.asarray(lp, jnp.float32))
    pm = gaussian_model(np.array([[2.0, 0.0], [0.0, 2.0]]), np.ones((2, 2)))
    return om, pm


def test_within_task_switching_moves_to_the_true_types_policy_at_a_boundary():
    om, pm = _switch_models()
    lb = jnp.log(jnp.array([0.9, 0.1]))
    pol = jnp.int32(0)  # best for type 0, but the human is type 1
    switched_at = None
    for seg in range(5):
        codes = np.array([1, 1, 0, 1, 1])
        lb, pol, info = update_and_select_within_task("greedy", KEY, om, pm, lb, pol, codes)
        if bool(info.switched):
            switched_at = seg
            break
    assert switched_at == 0 and int(pol) == 1
    assert float(jnp.exp(lb)[1]) == pytest.approx(0.1 * 4**3 / (0.9 + 0.1 * 4**3), abs=1e-5)
    # hysteresis: a margin larger than any score gap keeps the policy
    lb2, pol2, info2 = update_and_select_within_task(
        "greedy", KEY, om, pm, jnp.log(jnp.array([0.9, 0.1])), 0, np.array([1, 1, 0, 1, 1]), switch_margin=10.0)
    assert int(pol2) == 0 and not bool(info2.switched)
    np.testing.assert_allclose(np.asarray(lb2), np.asarray(lb), atol=1e-6)


def test_within_task_step_is_jittable():
    om, pm = _switch_models()
    f = jax.jit(lambda lb, p, c: update_and_select_within_task("ei", KEY, om, pm, lb, p, c))
    lb, pol, info = f(uniform_log_belief(2), jnp.int32(0), jnp.array([1, 1, 1]))
    assert int(pol) == 1 and bool(info.switched) and info.scores.shape == (2,)


def test_regret_is_oracle_minus_obtained():
    assert int(oracle_policy(PM, 0)) == 0 and int(oracle_policy(MU, 2)) == 1
    assert float(regret(PM, 0, 1)) == pytest.approx(2.0)
    assert float(regret(PM, 1, 1)) == pytest.approx(0.0)
    assert float(regret(MU, 1, 0, obtained=1.5)) == pytest.approx(-0.1, abs=1e-6)
    r = jax.vmap(lambda t, p: regret(PM, t, p))(jnp.arange(3), jnp.array([0, 0, 1]))
    np.testing.assert_allclose(np.asarray(r), [0.0, 0.4, 0.0], atol=1e-6)
    u = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)  # [policies, types, tasks]
    assert float(regret_from_rollouts(u, 1, 0, 2)) == pytest.approx(u[1, 1, 2] - u[0, 1, 2])
    assert float(regret_from_rollouts(u, 1, 1, 2)) == 0.0
    with pytest.raises(ValueError, match=r"\[n_types, n_policies\]"):
        regret(np.zeros(3), 0, 0)


def test_closed_loop_on_the_original_models_identifies_the_type_and_ei_regret_falls(reference_dir):
    """Tasks drawn from the original's own observation model (a model-consistent loop, no simulator):
    scanned over tasks, vmapped over seeds and true types, the belief finds the true type."""
    import warnings

    from fabric_jax.abps.observation_model import load_original_models
    from fabric_jax.abps.type_belief import type_belief_update

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = load_original_models(reference_dir / "abps" / "sim_exp4_7000t.mat")
    n_tasks, n_steps = 8, 40

    def run(key, true_type):
        def task(lb, k):
            k1, k2 = jax.random.split(k)
            pol = select_policy("ei", k1, jnp.exp(lb), m.perf)
            codes = jax.random.categorical(k2, m.obs.log_probs[pol, true_type], shape=(n_steps,))
            lb, _ = type_belief_update(m.obs, lb, pol, codes, hazard=0.0)
            return lb, (regret(m.perf, true_type, pol), jnp.argmax(lb))
        _, (r, guess) = jax.lax.scan(task, uniform_log_belief(10), jax.random.split(key, n_tasks))
        return r, guess

    types = jnp.tile(jnp.arange(10), 4)
    keys = jax.random.split(jax.random.key(11), types.shape[0])
    r, guess = jax.jit(jax.vmap(run))(keys, types)
    r, guess = np.asarray(r), np.asarray(guess)
    assert (guess[:, -1] == np.asarray(types)).mean() >= 0.9
    assert np.all(r >= -1e-6)
    assert r[:, -3:].mean() < r[:, 0].mean()
