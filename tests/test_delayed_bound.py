"""The two-step delayed-state upper bound (fabric_jax.solvers.delayed_bound) and its use in the solver: it is an
upper bound (Tiger: above SARSOP's lower bound; small random models: above a long-run lower bound), never above
FIB (the three-step one never above the two-step one), and the two-step one is what lowers the user-study A-POMDP's upper bound at b0 (FIB 161.5 -> 147.8)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.models.library import base_apomdp
from fabric_jax.models.pomdp import POMDP
from fabric_jax.solvers import delayed_bound as udelay
from fabric_jax.solvers.pbvi import PBVIConfig, init, prepare, solve_pomdp, solver_inputs

SARSOP_TIGER_LOWER = 19.3711


def _tiger():
    T = np.stack([np.eye(2), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    O = np.stack([np.array([[0.85, 0.15], [0.15, 0.85]]), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    r = np.array([[-1.0, -1.0], [-100.0, 10.0], [10.0, -100.0]])
    return POMDP(T=T, O=O, R=np.broadcast_to(r[:, :, None], (3, 2, 2)).copy(), gamma=np.float64(0.95),
                 b0=np.array([0.5, 0.5]), name="tiger")


def _random_model(seed, S=3, A=2, Z=2):
    rng = np.random.default_rng(seed)
    T = rng.dirichlet(np.full(S, 0.5), size=(A, S))
    O = rng.dirichlet(np.full(Z, 0.5), size=(A, S))
    R = np.broadcast_to(rng.normal(size=(A, S, 1)) * 3, (A, S, S)).copy()
    return POMDP(T=T, O=O, R=R, gamma=np.float64(0.9), b0=rng.dirichlet(np.ones(S)), name=f"random{seed}")


def _tables(m, delay):
    cfg = PBVIConfig(upper_delay=delay, grid=0)
    return prepare(solver_inputs(m, cfg), cfg)


def _bounds_at(tb, beliefs):
    """(FIB, U2, U3) at beliefs (N, S)."""
    fib = jnp.max(beliefs @ tb.Qf.T, axis=-1)
    return tuple(np.asarray(x) for x in (fib, udelay.delayed_value(tb.W, tb.inp.gamma, beliefs),
                                         udelay.delayed_value(tb.W3, tb.inp.gamma, beliefs)))


def test_tiger_delayed_bounds_are_below_fib_and_above_the_optimum():
    tb = _tables(_tiger(), 3)
    fib, u2, u3 = _bounds_at(tb, tb.inp.b0[None])
    assert u3[0] >= SARSOP_TIGER_LOWER - 1e-3  # a policy's value: no upper bound is below it
    assert u3[0] <= u2[0] + 1e-4 and u2[0] <= fib[0] - 1.0, (u3, u2, fib)  # each tighter than FIB at b0


def test_delayed_bound_is_an_upper_bound_on_random_models():
    """Below FIB at random beliefs, above a long-run lower bound at b0, positively homogeneous."""
    ref_cfg = PBVIConfig(n_beliefs=32, max_iter=40, grid=0, tol=1e-6)
    rng = np.random.default_rng(7)
    for seed in range(2):
        m = _random_model(seed)
        tb = _tables(m, 3)
        beliefs = jnp.asarray(rng.dirichlet(np.ones(3), size=64), tb.r.dtype)
        fib, u2, u3 = _bounds_at(tb, beliefs)
        tol = 1e-4 * np.abs(fib).max()
        assert (u2 <= fib + tol).all() and (u3 <= u2 + tol).all()
        np.testing.assert_allclose(_bounds_at(tb, 2.5 * beliefs)[2], 2.5 * u3, rtol=1e-5, atol=1e-4)
        ref = float(solve_pomdp(m, ref_cfg).lower)
        u0 = float(_bounds_at(tb, tb.inp.b0[None])[2][0])
        assert u0 >= ref - 1e-4 * max(1.0, abs(ref)), (seed, u0, ref)


def test_delayed_bound_lowers_the_user_study_upper_bound_and_the_default_is_fib():
    m = base_apomdp("user_study")
    key = jax.random.PRNGKey(0)
    assert PBVIConfig().upper_delay == 1  # PBVIConfig's default (the pipeline's solve) is FIB alone
    cfg = PBVIConfig(n_beliefs=8, grid=0, upper_delay="auto")
    tb = prepare(solver_inputs(m, cfg), cfg)
    assert tb.W is not None
    st = init(tb, key, cfg)
    fib_corners = np.asarray(jnp.max(tb.Qf, axis=0))
    assert fib_corners[0] == pytest.approx(161.52, abs=0.05)  # b0 is the corner of state 0
    assert float(st.upper) == pytest.approx(147.80, abs=0.05)  # the table's value at b0
    assert float(st.upper) >= 138.8  # above the best lower bound found (fabric-solve, 300 s)
    assert (np.asarray(st.upper_corners) <= fib_corners - 10.0).all()
    with pytest.raises(ValueError, match="upper_delay=4"):
        PBVIConfig(upper_delay=4)
