"""Fitting T and O from synthetic logs of a known model: supervised counts, gradient ML, EM."""

import jax
import numpy as np
import pytest

from fabric_jax.learning.sequences import make_sequences
from fabric_jax.learning.supervised import fit_supervised
from fabric_jax.learning.synthetic import sample_sequences
from fabric_jax.learning.unsupervised import fit_em, fit_gradient, sequence_loglik
from fabric_jax.models.pomdp import POMDP, validate


def _random_model(seed, S=4, A=2, Z=3, zero_frac=0.3):
    rng = np.random.default_rng(seed)
    T = rng.dirichlet(np.ones(S), size=(A, S))
    O = rng.dirichlet(np.ones(Z) * 2, size=(A, S))
    # a zero structure the fit must keep
    mask = rng.random(T.shape) < zero_frac
    mask[..., 0] = False
    T = np.where(mask, 0, T)
    T /= T.sum(-1, keepdims=True)
    R = rng.normal(size=(A, S, S))
    return POMDP(T=T, O=O, R=R, gamma=np.float64(0.95), b0=np.ones(S) / S, name="truth")


@pytest.fixture(scope="module")
def truth():
    return _random_model(0)


@pytest.fixture(scope="module")
def prior_model(truth):
    """A wrong starting model with the truth's support: uniform over the support."""
    T = (truth.T > 0).astype(float)
    T /= T.sum(-1, keepdims=True)
    O = np.ones_like(truth.O) / truth.O.shape[-1]
    return truth.replace(T=T, O=O, name="prior")


def _err(a, b, weight=None):
    return float(np.abs(a - b).max())


def test_supervised_error_bound_and_shrinks_with_10x_data(truth, prior_model):
    small = sample_sequences(jax.random.key(1), truth, 200, 20)
    big = sample_sequences(jax.random.key(2), truth, 2000, 20)
    f_small = fit_supervised(prior_model, small, strength=2.0)
    f_big = fit_supervised(prior_model, big, strength=2.0)
    e_small = max(_err(f_small.model.T, truth.T), _err(f_small.model.O, truth.O))
    e_big = max(_err(f_big.model.T, truth.T), _err(f_big.model.O, truth.O))
    assert e_small < 0.1
    assert e_big < e_small / 2
    assert validate(f_big.model) == []
    assert np.all(f_big.model.T[truth.T == 0] == 0), "fitted T must keep the zero structure"
    assert f_big.ess_T.shape == (2, 4) and np.all(f_big.ess_T >= 2.0)


def test_supervised_reports_counts_outside_support(truth, prior_model):
    seqs = sample_sequences(jax.random.key(3), truth, 5, 5)
    forbidden = prior_model.replace(T=np.eye(4)[None].repeat(2, 0))
    fit = fit_supervised(forbidden, seqs, strength=1.0)
    assert fit.outside_support_T > 0
    assert np.all(fit.model.T == forbidden.T)


def test_loglik_is_highest_under_truth(truth, prior_model):
    seqs = sample_sequences(jax.random.key(4), truth, 100, 30)
    assert float(sequence_loglik(truth, seqs).sum()) > float(sequence_loglik(prior_model, seqs).sum())
    assert np.all(np.isfinite(np.asarray(sequence_loglik(truth, seqs))))


def test_gradient_fit_increases_likelihood_and_keeps_support(truth, prior_model):
    seqs = sample_sequences(jax.random.key(5), truth, 400, 30)
    fit = fit_gradient(prior_model, seqs, steps=150, learning_rate=0.05)
    assert fit.loglik[-1] > fit.loglik[0] + 0.05
    assert validate(fit.model) == []
    assert np.all(fit.model.T[truth.T == 0] == 0)
    ll_fit = float(sequence_loglik(fit.model, seqs).sum())
    assert ll_fit > float(sequence_loglik(prior_model, seqs).sum())


def test_em_fit_monotone_likelihood(truth, prior_model):
    seqs = sample_sequences(jax.random.key(6), truth, 300, 30)
    fit = fit_em(prior_model, seqs, iterations=25)
    ll = np.asarray(fit.loglik)
    assert np.all(np.diff(ll) > -1e-4), "EM must not decrease the likelihood"
    assert ll[-1] > ll[0]
    assert validate(fit.model) == []
    assert np.all(fit.model.T[truth.T == 0] == 0)


@pytest.mark.parametrize(
    "actions, obs, states, message",
    [
        ([], [], None, "no sequences"),
        ([[0, 1]], [[0]], None, "sequence 0 has 2 actions but 1 observations"),
        ([[0, 7]], [[0, 1]], None, "sequence 0 step 1: unknown action 7"),
        ([[0, 1]], [[0, 9]], None, "sequence 0 step 1: unknown observation 9"),
        ([[0, 1]], [[0, 1]], [[0, 1]], "sequence 0 has 2 states for 2 steps"),
        ([[]], [[]], None, "sequence 0 is empty"),
    ],
)
def test_bad_sequences_refused(actions, obs, states, message):
    with pytest.raises(ValueError, match=message):
        make_sequences(actions, obs, states, n_actions=2, n_obs=3, n_states=4)


# ----------------------------------------------------------------------------- step tables

import pandas as pd  # noqa: E402

from fabric_jax.learning.data import load_sequences, sequences_from_table  # noqa: E402


def _named(truth):
    return truth.replace(states=tuple(f"s{i}" for i in range(4)), actions=("idle", "grasp"),
                         observations=("o0", "o1", "o2"))


def test_step_table_roundtrip_parquet_and_csv(tmp_path, truth):
    model = _named(truth)
    seqs = sample_sequences(jax.random.key(7), model, 5, 6)
    rows = []
    for i in range(5):
        for t in range(6):
            rows.append(dict(sequence=f"ep{i}", step=t, action=model.actions[seqs.actions[i, t]],
                             observation=int(seqs.obs[i, t]), state=f"s{seqs.states[i, t + 1]}",
                             state_before=f"s{seqs.states[i, 0]}" if t == 0 else None))
    df = pd.DataFrame(rows).sample(frac=1.0, random_state=0)  # order must not matter
    for suffix in (".parquet", ".csv"):
        path = tmp_path / f"steps{suffix}"
        df.to_parquet(path) if suffix == ".parquet" else df.to_csv(path, index=False)
        back = load_sequences(path, model, need_states=True)
        order = np.argsort([f"ep{i}" for i in range(5)])
        np.testing.assert_array_equal(back.actions, seqs.actions[order])
        np.testing.assert_array_equal(back.obs, seqs.obs[order])
        np.testing.assert_array_equal(back.states, seqs.states[order])


@pytest.mark.parametrize(
    "rows, message",
    [
        ([dict(sequence=0, step=0, action="fly", observation=0)], "row 0: unknown action 'fly'"),
        ([dict(sequence=0, step=0, action=0, observation=5)], "row 0: observation 5 out of range"),
        ([dict(sequence=0, step=0, action=0)], "missing column.*observation"),
        ([dict(sequence=0, step=0, action=0, observation=0), dict(sequence=0, step=0, action=1, observation=1)],
         "repeats a step number"),
    ],
)
def test_bad_step_tables_refused(rows, message, truth):
    with pytest.raises(ValueError, match=message):
        sequences_from_table(pd.DataFrame(rows), _named(truth), source="lab.csv")


def test_empty_file_refused(tmp_path, truth):
    p = tmp_path / "empty.csv"
    p.write_text("")
    with pytest.raises(ValueError, match="empty.csv: empty file"):
        load_sequences(p, _named(truth))
