"""Point-based POMDP solver: bounds against SARSOP on Tiger and Hallway, batching, policy lookup, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.models.pomdp import POMDP, ModelError, stack
from fabric_jax.solvers.pbvi import PBVIConfig, solve_pomdp, solve_pomdp_batch
from fabric_jax.solvers.policy import policy_action, policy_value

SARSOP_TIGER = (19.3711, 19.3721)
SARSOP_HALLWAY_100S = (0.9950, 1.2057)

TIGER_CFG = PBVIConfig(n_beliefs=64, max_iter=300, tol=1e-4)


def tiger(accuracy=0.85, listen_cost=-1.0):
    """The classic Tiger problem, built by hand (states: tiger-left, tiger-right)."""
    T = np.stack([np.eye(2), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    O = np.stack([np.array([[accuracy, 1 - accuracy], [1 - accuracy, accuracy]]), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    r = np.array([[listen_cost, listen_cost], [-100.0, 10.0], [10.0, -100.0]])  # r[a, s]
    R = np.broadcast_to(r[:, :, None], (3, 2, 2)).copy()
    return POMDP(T=T, O=O, R=R, gamma=np.float64(0.95), b0=np.array([0.5, 0.5]),
                 states=("tiger-left", "tiger-right"), actions=("listen", "open-left", "open-right"),
                 observations=("obs-left", "obs-right"), name="tiger")


@pytest.fixture(scope="module")
def tiger_policy():
    return solve_pomdp(tiger(), TIGER_CFG)


def test_tiger_lower_bound_within_1pct_of_sarsop(tiger_policy):
    p = tiger_policy
    lo, up = float(p.lower), float(p.upper)
    assert abs(lo - SARSOP_TIGER[0]) <= 0.01 * SARSOP_TIGER[0]
    assert lo <= SARSOP_TIGER[1] + 1e-3  # a lower bound cannot exceed SARSOP's upper bound
    assert up >= SARSOP_TIGER[0] - 1e-3  # an upper bound cannot be below SARSOP's lower bound
    assert up >= lo
    assert bool(p.converged)
    assert float(p.gap) <= 1e-4 * abs(up) + 1e-6 + 1e-6


def test_tiger_loaded_file_gives_same_bounds(bench_dir, tiger_policy):
    from fabric_jax.models.io import load_model

    p = solve_pomdp(load_model(bench_dir / "Tiger.pomdp"), TIGER_CFG)
    assert float(p.lower) == pytest.approx(float(tiger_policy.lower), rel=1e-5)
    assert float(p.upper) == pytest.approx(float(tiger_policy.upper), rel=1e-5)


def test_policy_action_is_one_matrix_product(tiger_policy):
    p = tiger_policy
    beliefs = jnp.array([[0.5, 0.5], [0.99, 0.01], [0.01, 0.99], [0.7, 0.3]])
    vals = np.asarray(beliefs) @ np.asarray(p.alphas).T  # (4, K)
    vals[:, ~np.asarray(p.valid)] = -np.inf
    want = np.asarray(p.actions)[np.argmax(vals, axis=1)]
    np.testing.assert_array_equal(np.asarray(policy_action(p, beliefs)), want)
    # Tiger's optimal behaviour: listen when unsure, open the other door when sure
    assert list(np.asarray(policy_action(p, beliefs))[:3]) == [0, 2, 1]
    assert float(policy_value(p, beliefs[:1])[0]) == pytest.approx(float(p.lower), rel=1e-6)
    assert p.action_names == ("listen", "open-left", "open-right")


def test_iteration_cap_reports_not_converged():
    p = solve_pomdp(tiger(), PBVIConfig(n_beliefs=64, max_iter=3, tol=1e-4))
    assert int(p.iterations) == 3
    assert not bool(p.converged)
    assert float(p.gap) > 1e-4 * abs(float(p.upper))
    assert float(p.upper) >= float(p.lower)  # bounds stay bounds while unconverged
    assert float(p.lower) <= SARSOP_TIGER[1] and float(p.upper) >= SARSOP_TIGER[0]


def test_batch_equals_single_solves():
    models = [tiger(0.85), tiger(0.8), tiger(0.9, listen_cost=-2.0)]
    key = jax.random.PRNGKey(3)
    pb = solve_pomdp_batch(stack(models), TIGER_CFG, key)
    assert pb.alphas.shape[0] == 3 and pb.lower.shape == (3,)
    keys = jax.random.split(key, 3)
    for i, m in enumerate(models):
        p1 = solve_pomdp(m, TIGER_CFG, keys[i])
        assert float(pb.lower[i]) == pytest.approx(float(p1.lower), rel=1e-4)
        assert float(pb.upper[i]) == pytest.approx(float(p1.upper), rel=1e-4)
        assert bool(pb.converged[i]) == bool(p1.converged)
    # the perturbations matter: a noisier sensor is worth less
    assert float(pb.lower[1]) < float(pb.lower[0]) < float(pb.upper[0])


def test_compacted_policy_keeps_b0_value(tiger_policy):
    cfg = PBVIConfig(n_beliefs=64, max_iter=300, tol=1e-4, n_alphas=8)
    p = solve_pomdp(tiger(), cfg)
    assert p.alphas.shape == (8, 2)
    assert float(p.lower) == pytest.approx(float(tiger_policy.lower), rel=1e-5)


def test_bad_models_refused():
    m = tiger()
    O = np.array(m.O, copy=True)
    O[0, 1, 0] = 0.5  # row sums to 1.35
    with pytest.raises(ModelError, match=r"O\[a=listen, s'=tiger-right\]"):
        solve_pomdp(m.replace(O=O), TIGER_CFG)
    with pytest.raises(ModelError, match="shape"):
        solve_pomdp(m.replace(O=np.asarray(m.O)[:2]), TIGER_CFG)
    with pytest.raises(ModelError, match="gamma"):
        solve_pomdp(m.replace(gamma=np.float64(1.0)), TIGER_CFG)
    with pytest.raises(ModelError, match="batch index 1"):
        solve_pomdp_batch(stack([m, m.replace(O=O)]), TIGER_CFG)
    with pytest.raises(ValueError, match="upper"):
        PBVIConfig(upper="lp")


def test_hallway_lower_bound_within_2pct_of_sarsop(bench_dir):
    from fabric_jax.models.io import load_model

    m = load_model(bench_dir / "Hallway.pomdp")
    p = solve_pomdp(m, PBVIConfig(n_beliefs=320, max_iter=100, upper="fib"), jax.random.PRNGKey(0))
    lo, up = float(p.lower), float(p.upper)
    assert lo >= 0.98 * SARSOP_HALLWAY_100S[0]
    assert lo <= SARSOP_HALLWAY_100S[1]  # below SARSOP's upper bound
    assert up >= SARSOP_HALLWAY_100S[0]  # above SARSOP's lower bound
    assert not bool(p.converged)  # FIB alone is far from tight here, and the result says so
    # unconverged: stopped at the cap, or after at least stall_iter iterations without a bound moving
    assert PBVIConfig().stall_iter <= int(p.iterations) <= 100
    assert float(p.gap) > 0.01 * abs(up)


def test_apomdp_policy_graph_sweeps_raise_lower_bound_and_bounds_stay_consistent():
    """On the base A-POMDP (gamma 0.98) the cheap policy-graph sweeps raise the lower bound at equal
    iterations, and every solve's bounds bracket every other's (both are valid bounds)."""
    from fabric_jax.models.library import user_study_apomdp

    m = user_study_apomdp()
    plain = solve_pomdp(m, PBVIConfig(n_beliefs=16, max_iter=12, sweeps=0, stall_iter=100))
    swept = solve_pomdp(m, PBVIConfig(n_beliefs=16, max_iter=12, sweeps=30, stall_iter=100))
    assert int(plain.iterations) == int(swept.iterations) == 12
    assert float(swept.lower) > float(plain.lower) + 5.0
    for p in (plain, swept):
        assert not bool(p.converged) and float(p.gap) > 0
    assert float(swept.lower) <= float(plain.upper) and float(plain.lower) <= float(swept.upper)
    assert float(swept.upper) <= float(plain.upper) + 1e-3  # sweeps never loosen the upper bound
