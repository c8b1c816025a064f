"""Random T/O perturbation: zero structure, stochasticity, reproducibility, batching, concentration limit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.models.pomdp import POMDP, check, unstack
from fabric_jax.models.perturb import perturb, perturb_batch, perturb_rows

A, S, Z = 3, 6, 5


def random_model(seed: int) -> POMDP:
    """A valid POMDP with zeros in many rows, one deterministic row per action and tiny entries."""
    rng = np.random.default_rng(seed)

    def rows(shape):
        x = rng.gamma(0.5, size=shape) * (rng.random(shape) < 0.6)
        x[..., 0] += 1e-3  # no empty rows
        x[:, 0, :] = 0.0
        x[:, 0, -1] = 1.0  # a single-nonzero row per action
        x[:, 1, 1] = 1e-4 * x[:, 1].sum(-1)  # a tiny entry inside the support
        return x / x.sum(-1, keepdims=True)

    b0 = rng.dirichlet(np.ones(S))
    return POMDP(T=rows((A, S, S)), O=rows((A, S, Z)), R=rng.normal(size=(A, S, S)), gamma=np.float64(0.95),
                 b0=b0, states=tuple(f"s{i}" for i in range(S)), actions=("a", "b", "c"),
                 observations=tuple(f"z{i}" for i in range(Z)), name="rand")


@pytest.fixture(scope="module")
def base():
    return random_model(0)


@pytest.fixture(scope="module")
def batch64(base):
    return perturb_batch(jax.random.key(1), base, 64, concentration=50.0)


def test_batch_shapes_and_unchanged_fields(base, batch64):
    assert batch64.T.shape == (64, A, S, S) and batch64.O.shape == (64, A, S, Z)
    assert batch64.states == base.states and batch64.observations == base.observations
    np.testing.assert_allclose(np.asarray(batch64.R), np.broadcast_to(base.R, (64, A, S, S)), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(batch64.b0), np.broadcast_to(base.b0, (64, S)), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(batch64.gamma), np.full(64, 0.95), rtol=1e-6)


def test_zero_structure_kept_exactly(base, batch64):
    for field in ("T", "O"):
        p = np.asarray(getattr(base, field)) > 0
        q = np.asarray(getattr(batch64, field))
        np.testing.assert_array_equal(q > 0, np.broadcast_to(p, q.shape), err_msg=field)
        assert np.all(q >= 0)


def test_rows_are_stochastic_and_models_valid(batch64):
    for field in ("T", "O"):
        sums = np.asarray(getattr(batch64, field), np.float64).sum(-1)
        np.testing.assert_allclose(sums, 1.0, atol=1e-5, err_msg=field)
    for m in unstack(batch64)[:8]:
        check(m.as_numpy(), atol=1e-5)


def test_single_nonzero_rows_unchanged(base, batch64):
    T = np.asarray(batch64.T)
    np.testing.assert_array_equal(T[:, :, 0, :], np.broadcast_to(np.asarray(base.T, np.float32)[:, 0, :], T[:, :, 0, :].shape))


def test_rows_actually_change(base, batch64):
    d = np.abs(np.asarray(batch64.T) - np.asarray(base.T, np.float32))[:, :, 1:, :]
    assert d.max() > 1e-3
    assert np.abs(np.asarray(batch64.O) - np.asarray(base.O, np.float32)).max() > 1e-3


def test_reproducible_per_key_and_batch_matches_single(base, batch64):
    keys = jax.random.split(jax.random.key(1), 64)
    m3a = perturb(keys[3], base)
    m3b = perturb(keys[3], base)
    np.testing.assert_array_equal(np.asarray(m3a.T), np.asarray(m3b.T))
    np.testing.assert_array_equal(np.asarray(m3a.O), np.asarray(m3b.O))
    np.testing.assert_allclose(np.asarray(m3a.T), np.asarray(batch64.T[3]), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(m3a.O), np.asarray(batch64.O[3]), rtol=1e-6, atol=1e-7)


def test_different_keys_differ(batch64):
    T = np.asarray(batch64.T).reshape(64, -1)
    O = np.asarray(batch64.O).reshape(64, -1)
    assert len({r.tobytes() for r in T}) == 64
    assert len({r.tobytes() for r in O}) == 64


def test_vmap_over_keys_gives_a_stacked_batch(base):
    keys = jax.random.split(jax.random.key(7), 64)
    out = jax.jit(jax.vmap(lambda k: perturb(k, base, 20.0)))(keys)
    assert isinstance(out, POMDP) and out.T.shape == (64, A, S, S) and out.b0.shape == (64, S)


def test_mean_is_base_and_spread_shrinks_with_concentration(base, batch64):
    mean = np.asarray(batch64.T).mean(0)
    assert np.abs(mean - base.T).max() < 0.08
    spreads = []
    for c in (5.0, 500.0, 1e6):
        b = perturb_batch(jax.random.key(2), base, 16, concentration=c)
        spreads.append(np.abs(np.asarray(b.T) - base.T).max())
    assert spreads[0] > spreads[1] > spreads[2]
    assert spreads[2] < 5e-3


def test_tiny_concentration_keeps_support_without_underflow(base):
    b = perturb_batch(jax.random.key(3), base, 16, concentration=1e-3)
    for field in ("T", "O"):
        p = np.asarray(getattr(base, field)) > 0
        q = np.asarray(getattr(b, field))
        np.testing.assert_array_equal(q > 0, np.broadcast_to(p, q.shape))
        np.testing.assert_allclose(q.astype(np.float64).sum(-1), 1.0, atol=1e-5)
        assert np.all(np.isfinite(q))


def test_flags_select_tables(base):
    k = jax.random.key(4)
    only_o = perturb(k, base, perturb_T=False)
    np.testing.assert_array_equal(np.asarray(only_o.T), np.asarray(base.T, np.float32))
    assert np.abs(np.asarray(only_o.O) - base.O).max() > 1e-3
    only_t = perturb(k, base, perturb_O=False)
    np.testing.assert_array_equal(np.asarray(only_t.O), np.asarray(base.O, np.float32))


def test_perturb_rows_edge_cases():
    rows = jnp.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.5, 0.5, 0.0]])
    q = np.asarray(perturb_rows(jax.random.key(0), rows, 10.0))
    np.testing.assert_array_equal(q[0], 0.0)  # all-zero row untouched
    np.testing.assert_array_equal(q[1], [0.0, 1.0, 0.0])
    assert q[2, 2] == 0.0 and q[2, 0] > 0 and q[2, 1] > 0


def test_bad_arguments_raise(base):
    with pytest.raises(ValueError, match="concentration"):
        perturb(jax.random.key(0), base, concentration=0.0)
    with pytest.raises(ValueError, match="unbatched"):
        perturb(jax.random.key(0), perturb_batch(jax.random.key(0), base, 2))
    with pytest.raises(ValueError, match="n must be"):
        perturb_batch(jax.random.key(0), base, 0)
    with pytest.raises(TypeError, match="POMDP"):
        perturb(jax.random.key(0), object())


@pytest.mark.parametrize("loader", ["user_study_apomdp", "simulation_apomdp"])
def test_shipped_base_models_keep_their_zero_structure(loader):
    from fabric_jax.models import library

    base = getattr(library, loader)()
    b = perturb_batch(jax.random.key(5), base, 8, concentration=50.0)
    for field in ("T", "O"):
        p = np.asarray(getattr(base, field)) > 0
        q = np.asarray(getattr(b, field))
        np.testing.assert_array_equal(q > 0, np.broadcast_to(p, q.shape), err_msg=f"{loader}.{field}")
        np.testing.assert_allclose(q.astype(np.float64).sum(-1), 1.0, atol=1e-5)
