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


# ----------------------------------------------------------------------------- human types

import jax.numpy as jnp  # noqa: E402

from fabric_jax.humans import likelihood as HL  # noqa: E402
from fabric_jax.humans import model as HM  # noqa: E402
from fabric_jax.learning import types as TY  # noqa: E402

_TRUE_TRAITS = np.array([0.3, 0.7, 0.6, 0.2], np.float32)


@pytest.fixture(scope="module")
def human_logs():
    """60 sequences of 30 observation codes of one simulated human against random robot actions."""
    prm = HM.make_params(jnp.asarray(_TRUE_TRAITS))
    n, length = 60, 30
    ra = jax.random.categorical(jax.random.key(10), jnp.log(jnp.asarray(HL.DEFAULT_ROBOT_PROBS)), shape=(n, length))
    ra = ra.astype(jnp.int32)
    codes = jax.vmap(lambda k, r: HL.simulate(k, prm, r)[2])(jax.random.split(jax.random.key(11), n), ra)
    return np.asarray(codes), np.asarray(ra)


def test_differentiable_params_match_make_params_and_gradient_matches_finite_differences(human_logs):
    x = jnp.asarray(_TRUE_TRAITS)
    ref, d = HM.make_params(x), TY.differentiable_params(x)
    scale = float(jnp.abs(ref.Q).max())
    np.testing.assert_allclose(np.asarray(d.Q), np.asarray(ref.Q), atol=1e-3 * scale)
    np.testing.assert_allclose(np.asarray(d.pi), np.asarray(ref.pi), atol=1e-3)
    codes, ra = human_logs[0][:8], human_logs[1][:8]
    g = np.asarray(jax.grad(lambda y: TY.type_loglik(y, codes, None, ra))(x))
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0
    h = 1e-3  # small: the greedy policy switches between 0.30 and 0.32 in expertise (a kink of the likelihood)
    for j in range(4):
        e = np.eye(4, dtype=np.float32)[j] * h
        fd = (float(TY.type_loglik(x + e, codes, None, ra)) - float(TY.type_loglik(x - e, codes, None, ra))) / (2 * h)
        assert abs(fd - g[j]) <= 0.1 * abs(g[j]) + 0.2, (j, fd, g[j])


def test_fitted_traits_of_a_simulated_human_lie_near_its_truth(human_logs):
    codes, ra = human_logs
    fit = TY.fit_type(codes, None, ra, grid_points=3, steps=40)
    err = np.abs(fit.traits - _TRUE_TRAITS)
    assert np.all(err < 0.25), (fit.traits, _TRUE_TRAITS)
    ll_truth = float(TY.type_loglik(jnp.asarray(_TRUE_TRAITS), codes, None, ra))
    assert fit.loglik >= ll_truth - 1.0, "the fit must explain the data at least as well as the truth (noise aside)"
    assert fit.loglik >= fit.grid_loglik.max() and fit.grid_loglik.shape == (81,)
    assert np.all(np.isfinite(fit.std)) and np.all(fit.std > 0) and np.all(fit.std < 0.5)
    assert fit.n_sequences == 60 and fit.n_steps == 60 * 30


@pytest.mark.parametrize(
    "codes, mask, ra, message",
    [
        (np.zeros((0, 3), int), None, None, "shape"),
        (np.array([[1, 600]]), None, None, "sequence 0 step 1: observation code 600"),
        (np.array([[1, 1]]), None, np.array([[0, 9]]), "sequence 0 step 1: unknown robot action 9"),
        (np.array([[1, 1]]), np.array([[True]]), None, "mask of shape"),
        (np.array([[1, 1]]), np.array([[False, False]]), None, "no unmasked steps"),
    ],
)
def test_bad_type_data_refused(codes, mask, ra, message):
    with pytest.raises(ValueError, match=message):
        TY.check_type_data(codes, mask, ra, source="lab")


def test_type_data_from_table_pools_pairs_and_derives_history():
    rows = []
    for pair in (0, 1):
        for task in (0, 1, 2):
            for step in range(3):
                rows.append(dict(pair=pair, type_id=7, task=task, step=step, code9=1 + step,
                                 robot_action="grasp" if (pair == 0 and task == 0 and step == 1) else "idle"))
    d = TY.type_data_from_table(pd.DataFrame(rows).sample(frac=1.0, random_state=0), "t")
    assert list(d) == [7]
    assert d[7]["codes"].shape == (6, 3) and np.all(d[7]["codes"] == [1, 2, 3])
    np.testing.assert_array_equal(d[7]["k_t"], [0, 1, 2, 0, 1, 2])
    np.testing.assert_array_equal(d[7]["n_r"], [0, 1, 1, 0, 0, 0])
    with pytest.raises(ValueError, match="row .*: unknown robot action 'wave'"):
        TY.type_data_from_table(pd.DataFrame([dict(step=0, code9=1, robot_action="wave", sequence=0)]), "t")


# ----------------------------------------------------------------------------- MCAP recordings

from fabric_jax.learning.mcap_input import table_from_mcap  # noqa: E402
from fabric_jax.runtime.recorder import McapRecorder  # noqa: E402


def _decision(task, step, action, z, obs=None):
    obs = [True] + [False] * 8 if obs is None else obs
    return dict(t=0.1 * step, reason="timeout", action=action, action_index=0, obs=obs, obs_class=z,
                belief=[0.25] * 4, latency_ms=1.0, task=task, step=step)


def test_runtime_recording_becomes_sequences(tmp_path, truth):
    model = _named(truth)
    path = tmp_path / "run.mcap"
    with McapRecorder(path) as rec:
        rec.write("observations", {"t": 0.0, "obs": [True] * 9})
        for task, acts in ((0, ["grasp", "idle", "grasp"]), (1, ["idle", "grasp"])):
            for k, a in enumerate(acts):
                rec.write("decisions", _decision(task, k + 1, a, (k + task) % 3), t=task + 0.1 * k)
    df = table_from_mcap(path)
    assert list(df.sequence.unique()) == [0, 1] and len(df) == 5
    seqs = load_sequences(path, model)
    # row k: the action of decision k - 1 (idle first), the observation class of decision k
    np.testing.assert_array_equal(seqs.actions, [[0, 1, 0], [0, 0, 0]])
    np.testing.assert_array_equal(seqs.obs, [[0, 1, 2], [1, 2, 0]])
    np.testing.assert_array_equal(seqs.mask, [[True] * 3, [True, True, False]])
    assert int(df.code9.iloc[0]) == 1


def test_bad_recordings_refused(tmp_path, truth):
    model = _named(truth)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.mcap: empty file"):
        load_sequences(empty, model)
    none = tmp_path / "none.mcap"
    with McapRecorder(none) as rec:
        rec.write("observations", {"t": 0.0})
    with pytest.raises(ValueError, match="none.mcap: no decision messages"):
        load_sequences(none, model)
    bad = tmp_path / "bad.mcap"
    with McapRecorder(bad) as rec:
        rec.write("decisions", _decision(0, 1, "fly", 0))
        rec.write("decisions", _decision(0, 2, "grasp", 1))
    with pytest.raises(ValueError, match="bad.mcap: message 1: unknown action 'fly'"):
        load_sequences(bad, model)
    short = tmp_path / "short.mcap"
    with McapRecorder(short) as rec:
        rec.write("decisions", _decision(0, 1, "idle", 0))
        rec.write("decisions", _decision(0, 2, "idle", 1, obs=[True] * 7))
    with pytest.raises(ValueError, match="short.mcap: /fabric/decisions message 1: obs has 7 values"):
        load_sequences(short, model)
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="garbage.mcap: not a readable MCAP"):
        load_sequences(garbage, model)


def test_simulator_recording_becomes_labelled_sequences(tmp_path):
    from fabric_jax.models.library import base_apomdp
    from fabric_jax.sim.recording import record_rollout
    from fabric_jax.sim.rollout import StepLog

    base = base_apomdp("user_study")
    seqs = sample_sequences(jax.random.key(12), base, 2, 5)
    P, L = 2, 5
    z = np.zeros((P, 1, L), np.int32)
    steps = StepLog(valid=np.ones((P, 1, L), bool), obs=np.zeros((P, 1, L, 9), bool), code9=z, code6=z,
                    obs_class=seqs.obs.reshape(P, 1, L), robot_action=seqs.actions.reshape(P, 1, L),
                    human_action=z, human_state=z, true_state=seqs.states[:, 1:].reshape(P, 1, L),
                    belief=np.full((P, 1, L, base.n_states), 1.0 / base.n_states, np.float32),
                    reward=np.zeros((P, 1, L), np.float32), duration=np.ones((P, 1, L), np.float32), subtask=z)
    path = record_rollout(tmp_path / "sim.mcap", steps, ids={"type_id": np.array([3, 4])}, state_names=base.states)
    back = load_sequences(path, base, need_states=True)
    np.testing.assert_array_equal(back.actions, seqs.actions)
    np.testing.assert_array_equal(back.obs, seqs.obs)
    np.testing.assert_array_equal(back.states[:, 1:], seqs.states[:, 1:])
