"""ABPS performance / observation models: fitting, CDFs, validation, and the original .mat loader."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.io
from scipy.stats import norm

from fabric_jax.abps.observation_model import (
    ObservationModel,
    check_models,
    encode_observables,
    fit_observation_model,
    load_original_models,
    validate_codes,
)
from fabric_jax.abps.performance import cdf, cdf_table, fit_performance, gaussian_model
from fabric_jax.solvers.policy import Policy


@pytest.fixture(scope="module")
def rollouts():
    rng = np.random.default_rng(1)
    n_p, n_t, n = 3, 4, 50
    loc = rng.normal(size=(n_p, n_t, 1)) * 3
    u = loc + rng.normal(size=(n_p, n_t, n))
    mask = rng.random((n_p, n_t, n)) > 0.2
    return u.astype(np.float32), mask


def test_gaussian_fit_matches_masked_numpy_and_transposes_axes(rollouts):
    u, mask = rollouts
    pm = fit_performance(u, "gaussian", mask)
    pop = fit_performance(u, "gaussian", mask, ddof=0)
    assert float(pop.sigma[0, 0]) == pytest.approx(u[0, 0][mask[0, 0]].astype(np.float64).std(), abs=1e-4)
    assert pm.mu.shape == (4, 3) and pm.kind == "gaussian"
    for p in range(3):
        for t in range(4):
            x = u[p, t][mask[p, t]].astype(np.float64)
            assert abs(float(pm.mu[t, p]) - x.mean()) < 1e-4
            assert abs(float(pm.sigma[t, p]) - x.std(ddof=1)) < 1e-4


def test_sigma_is_floored_for_deterministic_pairs():
    u = np.full((2, 2, 5), 3.0, np.float32)
    pm = fit_performance(u, sigma_floor=0.01)
    np.testing.assert_allclose(np.asarray(pm.sigma), 0.01)
    assert float(cdf(pm, 3.0, 0, 0)) == pytest.approx(0.5)


def test_gaussian_cdf_matches_scipy(rollouts):
    u, mask = rollouts
    pm = fit_performance(u, "gaussian", mask)
    for uu in (-2.0, 0.0, 1.5):
        ref = norm.cdf(uu, np.asarray(pm.mu, np.float64), np.asarray(pm.sigma, np.float64))
        np.testing.assert_allclose(np.asarray(cdf_table(pm, uu)), ref, atol=1e-5)
    assert float(cdf(pm, 0.3, 2, 1)) == pytest.approx(float(cdf_table(pm, 0.3)[2, 1]), abs=1e-6)


def test_ecdf_is_the_fraction_of_real_samples_below(rollouts):
    u, mask = rollouts
    pm = fit_performance(u, "ecdf", mask)
    assert pm.kind == "ecdf" and pm.samples.shape == (4, 3, 50)
    for uu in (-1.0, 0.5, 2.0):
        tab = np.asarray(cdf_table(pm, uu))
        for p in range(3):
            for t in range(4):
                x = u[p, t][mask[p, t]]
                assert tab[t, p] == pytest.approx((x <= uu).mean(), abs=1e-6)
                assert float(cdf(pm, uu, t, p)) == pytest.approx((x <= uu).mean(), abs=1e-6)
    # ECDF keeps mean/std for greedy and regret
    assert float(pm.mu[1, 2]) == pytest.approx(u[2, 1][mask[2, 1]].mean(), abs=1e-4)


def test_fit_performance_refuses_bad_input():
    u = np.zeros((2, 3, 4), np.float32)
    u[1, 2, 3] = np.nan
    with pytest.raises(ValueError, match=r"utilities\[policy=1, type=2, task=3\] = nan"):
        fit_performance(u)
    with pytest.raises(ValueError, match="kind must be one of"):
        fit_performance(np.zeros((2, 3, 4)), kind="beta")
    m = np.ones((2, 3, 4), bool)
    m[0, 1] = False
    with pytest.raises(ValueError, match=r"no task recorded for \(policy=0, type=1\)"):
        fit_performance(np.zeros((2, 3, 4)), mask=m)
    with pytest.raises(ValueError, match=r"\[n_policies, n_types, n_tasks\]"):
        fit_performance(np.zeros((2, 3)))


def test_fit_performance_is_jittable():
    u = jnp.arange(24.0).reshape(2, 3, 4)
    pm = jax.jit(lambda x: fit_performance(x, "ecdf"))(u)
    assert pm.samples.shape == (3, 2, 4)
    assert float(pm.mu[2, 1]) == pytest.approx(float(u[1, 2].mean()))


def test_observation_histogram_with_smoothing_and_mask():
    codes = np.array([[[0, 0, 1, 3, 3, 3]], [[2, 2, 2, 2, 0, 1]]])  # [2 policies, 1 type, 6 steps]
    mask = np.ones_like(codes, bool)
    mask[1, 0, 4:] = False
    om = fit_observation_model(codes, mask, n_codes=4, smoothing=1.0)
    assert om.log_probs.shape == (2, 1, 4)
    np.testing.assert_allclose(np.asarray(om.probs[0, 0]), np.array([3, 2, 1, 4]) / 10, atol=1e-6)
    np.testing.assert_allclose(np.asarray(om.probs[1, 0]), np.array([1, 1, 5, 1]) / 8, atol=1e-6)


def test_observation_model_9bit_option_and_encoding():
    bits = np.zeros((3, 9), bool)
    bits[0, 0] = True  # human detected -> 1
    bits[1, [0, 5]] = True  # detected + idle -> 33
    bits[2, 8] = True  # 9th observable -> 256
    codes = np.asarray(encode_observables(bits))
    np.testing.assert_array_equal(codes, [1, 33, 256])
    om = fit_observation_model(codes.reshape(1, 1, 3), n_codes=512, smoothing=0.5)
    assert om.n_codes == 512
    assert float(om.probs[0, 0, 256]) == pytest.approx(1.5 / (3 + 256))


def test_out_of_alphabet_codes_are_refused_with_position():
    codes = np.zeros((2, 2, 5), int)
    codes[1, 0, 3] = 64
    with pytest.raises(ValueError, match=r"codes\[1, 0, 3\] = 64 is outside the model's observation alphabet \[0, 64\)"):
        fit_observation_model(codes, n_codes=64)
    codes[1, 0, 3] = -1
    with pytest.raises(ValueError, match=r"= -1 is outside"):
        validate_codes(codes, 64)


def _models(n_t=3, n_p=2, n_c=4):
    pm = gaussian_model(np.zeros((n_t, n_p)), np.ones((n_t, n_p)))
    om = ObservationModel(jnp.full((n_p, n_t, n_c), -np.log(n_c), jnp.float32))
    return pm, om


def test_check_models_accepts_consistent_models():
    check_models(*_models())


def test_check_models_refuses_mismatched_counts():
    pm, _ = _models(n_t=3, n_p=2)
    _, om = _models(n_t=4, n_p=2)
    with pytest.raises(ValueError, match="mismatched models: obs_model has 2 policies x 4 types, perf_model has 2 policies x 3 types"):
        check_models(pm, om)


def test_check_models_refuses_nan_and_bad_sigma_and_unnormalised_rows():
    pm, om = _models()
    bad = pm.replace(mu=pm.mu.at[1, 0].set(jnp.nan))
    with pytest.raises(ValueError, match=r"perf_model.mu\[type=1, policy=0\] = nan: not finite"):
        check_models(bad, om)
    bad = pm.replace(sigma=pm.sigma.at[2, 1].set(0.0))
    with pytest.raises(ValueError, match=r"perf_model.sigma\[type=2, policy=1\] = 0.0: must be finite and > 0"):
        check_models(bad, om)
    om2 = ObservationModel(om.log_probs.at[1, 2, 0].set(0.0))
    with pytest.raises(ValueError, match=r"obs_model.log_probs\[policy=1, type=2\] sums to"):
        check_models(pm, om2)
    om3 = ObservationModel(om.log_probs.at[0, 1, 3].set(jnp.nan))
    with pytest.raises(ValueError, match=r"obs_model.log_probs\[policy=0, type=1, code=3\] = nan: NaN"):
        check_models(pm, om3)


def test_check_models_refuses_a_library_with_nan_bounds():
    pm, om = _models(n_p=2)
    lib = Policy(
        alphas=jnp.zeros((2, 1, 3)), actions=jnp.zeros((2, 1), jnp.int32), valid=jnp.ones((2, 1), bool),
        lower=jnp.array([0.0, jnp.nan]), upper=jnp.array([1.0, 1.0]),
        iterations=jnp.zeros(2, jnp.int32), converged=jnp.ones(2, bool),
    )
    with pytest.raises(ValueError, match=r"library.lower\[policy=1\] = nan: NaN bound"):
        check_models(pm, om, library=lib)
    check_models(pm, om, library=lib.replace(lower=jnp.array([0.0, 0.5])))
    lib3 = lib.replace(lower=jnp.zeros(3), upper=jnp.ones(3))
    with pytest.raises(ValueError, match="expected a leading policy axis of 2"):
        check_models(pm, om, library=lib3)


def test_load_original_sim_models(reference_dir):
    with pytest.warns(UserWarning, match=r"renormalised observation_model rows: \(reactive.pomdpx, expert_tired_collaborative.POMDPx\) sums to 0.9400"):
        m = load_original_models(reference_dir / "abps" / "sim_exp4_7000t.mat")
    raw = scipy.io.loadmat(reference_dir / "abps" / "sim_exp4_7000t.mat")
    assert m.perf.mu.shape == (10, 14) and m.obs.log_probs.shape == (14, 10, 64)
    np.testing.assert_allclose(np.asarray(m.perf.mu), raw["mu_model"], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.perf.sigma), raw["std_model"], rtol=1e-6)
    assert m.type_names[0] == "distracted_collaborative.POMDPx" and m.policy_names[-1] == "reactive.pomdpx"
    assert m.n_observables == 6
    assert {(a, b) for a, b, _ in m.renormalised_rows} == {(13, t) for t in range(4, 10)}
    check_models(m.perf, m.obs)
    om = raw["observation_model"]
    np.testing.assert_allclose(np.asarray(m.obs.probs[2, 5]), om[2, 5], rtol=1e-5, atol=1e-9)
    with pytest.raises(ValueError, match="rows do not sum to 1"):
        load_original_models(reference_dir / "abps" / "sim_exp4_7000t.mat", normalise=False)


def test_load_original_user_study_models(reference_dir):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # its rows sum to 1: no warning
        m = load_original_models(reference_dir / "abps" / "user_study_v3.mat")
    assert m.perf.mu.shape == (8, 12) and m.obs.log_probs.shape == (12, 8, 64)
    assert m.renormalised_rows == ()


def test_loader_refuses_mismatched_and_missing_fields(tmp_path):
    bad = tmp_path / "bad.mat"
    scipy.io.savemat(bad, {"mu_model": np.zeros((3, 2)), "std_model": np.ones((3, 2)),
                           "observation_model": np.full((2, 4, 64), 1 / 64)})
    with pytest.raises(ValueError, match=r"bad.mat: observation_model shape \(2, 4, 64\) does not match mu_model \(3, 2\)"):
        load_original_models(bad)
    scipy.io.savemat(bad, {"mu_model": np.zeros((3, 2)), "std_model": np.ones((3, 2))})
    with pytest.raises(ValueError, match="field 'observation_model' missing"):
        load_original_models(bad)
    scipy.io.savemat(bad, {"mu_model": np.zeros((3, 2)), "std_model": np.ones((3, 2)),
                           "observation_model": np.full((2, 3, 64), 1 / 64), "humtypes": np.array(["a", "b"])})
    with pytest.raises(ValueError, match="humtypes has 2 entries, the models have 3"):
        load_original_models(bad)
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_original_models(tmp_path / "nope.mat")
