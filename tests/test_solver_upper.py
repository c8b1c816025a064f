"""The Freudenthal-grid upper bound (fabric_jax.solvers.upper_bound) and its use in the point-based solver:
the interpolation is exact barycentric, every iterate stays an upper bound (Tiger: SARSOP's lower bound; small
random models: an independent lower bound), and it tightens the user-study A-POMDP's upper bound. The delayed-state
bounds (fabric_jax.solvers.delayed_bound) against the same references: below FIB, each deeper one (k = 2, 3, 4) below
the one before, above the optimum, also backed up over the tree below b0 (``upper_lookahead``) and with MacQueen's
shifts; the two-step one lowers the user-study A-POMDP's bound at b0 (161.5 -> 147.8)."""

import functools
from math import comb

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.models.library import base_apomdp
from fabric_jax.models.pomdp import POMDP
from fabric_jax.solvers import delayed_bound as udelay
from fabric_jax.solvers.pbvi import (MemoryLimitError, PBVIConfig, init, plan_memory, prepare, solve_pomdp,
                                     solver_inputs, step)
from fabric_jax.solvers.pbvi import _lookahead_upper, _start_value  # noqa: PLC2701 - the module's own kernels
from fabric_jax.solvers.upper_bound import (corner_indices, grid_points, grid_resolution, grid_size, interpolate,
                                            interpolation)

SARSOP_TIGER_LOWER = 19.3711


@pytest.mark.parametrize("S,M", [(2, 9), (5, 3), (12, 4)])
def test_grid_is_every_belief_in_multiples_of_one_over_m(S, M):
    P = grid_points(S, M)
    assert P.shape == (comb(M + S - 1, S - 1), S) == (grid_size(S, M), S)
    counts = P * M
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
    np.testing.assert_allclose(P.sum(-1), 1.0, atol=1e-12)
    assert len(np.unique(np.round(counts).astype(int), axis=0)) == len(P)
    np.testing.assert_array_equal(P[corner_indices(S, M)], np.eye(S))


@pytest.mark.parametrize("S,M", [(2, 9), (5, 3), (12, 4)])
def test_interpolation_is_a_convex_combination_of_grid_points_equal_to_the_belief(S, M):
    rng = np.random.default_rng(S * 10 + M)
    tau = rng.dirichlet(np.full(S, 0.4), size=300) * rng.uniform(0.1, 2.0, size=(300, 1))
    P = grid_points(S, M)
    tau[0] = 0.0  # zero mass: no weight
    tau[1] = 1.5 * P[len(P) // 2]  # a grid point itself: one vertex carries all the mass
    tau[2, :] = 0.0
    tau[2, -1] = 0.7  # a corner
    idx, w = (np.asarray(x) for x in interpolation(jnp.asarray(tau, jnp.float32), M))
    assert idx.shape == w.shape == (300, S)
    assert (w >= 0).all() and (idx >= 0).all() and (idx < len(P)).all()
    np.testing.assert_allclose(w.sum(-1), tau.sum(-1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.einsum("nk,nks->ns", w, P[idx]), tau, atol=2e-6)
    assert w[1].max() == pytest.approx(1.5, rel=1e-5) and P[idx[1, np.argmax(w[1])]] == pytest.approx(P[len(P) // 2])
    # a linear function is interpolated exactly
    c = rng.normal(size=S)
    np.testing.assert_allclose(np.asarray(interpolate(jnp.asarray(idx), jnp.asarray(w), jnp.asarray(P @ c))),
                               tau @ c, rtol=1e-4, atol=1e-4)


def test_resolution_choice_and_config_refusals():
    assert grid_resolution(12, 2048) == 4 and grid_resolution(2, 100) == 99
    assert grid_resolution(64, 2048) == 0  # M = 2 would need 2080 points
    assert PBVIConfig(grid="auto").resolved(12).grid == 4
    assert PBVIConfig(grid="auto", upper="fib").resolved(12).grid == 0
    assert PBVIConfig(grid="auto").resolved(300).grid == 0
    for bad in (1, -2, True, 2.5):
        with pytest.raises(ValueError, match="grid="):
            PBVIConfig(grid=bad)
    with pytest.raises(ValueError, match="grid_sweeps=0"):
        PBVIConfig(grid_sweeps=0)


def _tiger():
    T = np.stack([np.eye(2), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    O = np.stack([np.array([[0.85, 0.15], [0.15, 0.85]]), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    r = np.array([[-1.0, -1.0], [-100.0, 10.0], [10.0, -100.0]])
    return POMDP(T=T, O=O, R=np.broadcast_to(r[:, :, None], (3, 2, 2)).copy(), gamma=np.float64(0.95),
                 b0=np.array([0.5, 0.5]), name="tiger")


def test_tiger_grid_upper_bound_certifies_and_stays_above_sarsop_lower_bound():
    p = solve_pomdp(_tiger(), PBVIConfig(n_beliefs=32, max_iter=60, tol=1e-5, grid=200))
    lo, up = float(p.lower), float(p.upper)
    assert up >= SARSOP_TIGER_LOWER - 2e-3  # SARSOP's lower bound is a policy's value: no upper bound is below
    assert 0.0 <= up - lo <= 2e-3 * abs(up)


def _random_model(seed, S=3, A=2, Z=2):
    rng = np.random.default_rng(seed)
    T = rng.dirichlet(np.full(S, 0.5), size=(A, S))
    O = rng.dirichlet(np.full(Z, 0.5), size=(A, S))
    R = np.broadcast_to(rng.normal(size=(A, S, 1)) * 3, (A, S, S)).copy()
    return POMDP(T=T, O=O, R=R, gamma=np.float64(0.9), b0=rng.dirichlet(np.ones(S)), name=f"random{seed}")


_prepare = jax.jit(prepare, static_argnums=1)  # one program per model shape, not one per operation


@functools.lru_cache(maxsize=None)
def _ref_policy(seed):
    """A long-run solve of ``_random_model(seed)`` (many beliefs, no grid), shared by the tests."""
    return solve_pomdp(_random_model(seed), PBVIConfig(n_beliefs=48, max_iter=80, grid=0, tol=1e-6))


def _ref_lower(seed):
    """Its lower bound at b0."""
    return float(_ref_policy(seed).lower)


def test_every_grid_iterate_is_an_upper_bound_and_never_rises():
    """Step by step on small random models: the grid values and the bound at b0 never rise, stay finite, and
    every iterate stays above a lower bound computed without the grid (many beliefs, long run)."""
    cfg = PBVIConfig(n_beliefs=16, n_walkers=4, grid=12, grid_sweeps=5, max_iter=8)
    stepper = jax.jit(lambda tb, st: step(tb, st, cfg))
    for seed in range(2):
        m = _random_model(seed)
        ref = _ref_lower(seed)
        tb = prepare(solver_inputs(m, cfg), cfg)
        st = init(tb, jax.random.PRNGKey(seed), cfg)
        fib_b0 = float(jnp.max(tb.Qf @ tb.inp.b0))
        prev_grid, prev_up = np.asarray(st.upper_grid), float(st.upper)
        for _ in range(cfg.max_iter):
            st = stepper(tb, st)
            g, up = np.asarray(st.upper_grid), float(st.upper)
            assert np.isfinite(g).all() and np.isfinite(up)
            assert (g <= prev_grid + 1e-5).all() and up <= prev_up + 1e-5
            assert up >= ref - 1e-3 * max(1.0, abs(ref)), (seed, up, ref)
            prev_grid, prev_up = g, up
        assert float(st.upper) >= float(st.lower) - 1e-5
        assert float(st.upper) <= fib_b0 + 1e-5


_lookahead = jax.jit(_lookahead_upper, static_argnums=2)


def test_delayed_bounds_are_upper_bounds_on_random_models():
    """The two-, three- and four-step delayed-state bounds (fabric_jax.solvers.delayed_bound): below FIB (U4 below
    U3 below U2) at random beliefs, positively homogeneous, and at b0 above the long-run lower bound, also backed up
    over the full tree below b0 (two levels: below U4 there, still above the lower bound)."""
    rng = np.random.default_rng(7)
    cfg = PBVIConfig(upper_delay=4, grid=0)
    for seed in range(2):
        m = _random_model(seed)
        tb = _prepare(solver_inputs(m, cfg), cfg)
        beliefs = jnp.asarray(rng.dirichlet(np.ones(3), size=64), tb.r.dtype)
        fib = np.asarray(jnp.max(beliefs @ tb.Qf.T, axis=-1))
        u2, u3, u4 = (np.asarray(udelay.delayed_value(w, tb.inp.gamma, beliefs)) for w in (tb.W, tb.W3, tb.W4))
        tol = 1e-4 * np.abs(fib).max()
        assert (u2 <= fib + tol).all() and (u3 <= u2 + tol).all() and (u4 <= u3 + tol).all()
        np.testing.assert_allclose(udelay.delayed_value(tb.W4, tb.inp.gamma, 2.5 * beliefs), 2.5 * u4, rtol=1e-5,
                                   atol=1e-4)
        b0, ref = tb.inp.b0[None], _ref_lower(seed)
        u0, la = float(udelay.delayed_value(tb.W4, tb.inp.gamma, b0)[0]), float(_lookahead(tb, b0, 2)[0])
        assert ref - 1e-4 * max(1.0, abs(ref)) <= la <= u0 + tol, (seed, la, u0, ref)
        # MacQueen's shifts: 20 sweeps with them end nearer the limit (the plain iteration run to the end) than 20
        # without (measured 3e-4 against 0.04 and 0.37), and stay above it
        T, O, r, g = tb.inp.T, tb.inp.O, tb.r, float(tb.inp.gamma)
        vs, vp, lim = (np.asarray(udelay.delayed_table(T, O, r, g, tb.Qf, n, 1e-9, k=2, shift=sh)[0])
                       for n, sh in ((20, True), (20, False), (5000, False)))
        assert (vs >= lim - 1e-5 * np.abs(lim).max()).all()
        assert np.max(vs - lim) < 0.1 * np.max(vp - lim), (seed, np.max(vs - lim), np.max(vp - lim))


def test_grid_tightens_the_user_study_upper_bound():
    """The A-POMDP (12 states, gamma 0.98): with the M = 4 grid (1,365 points) a few iterations already bring the
    upper bound at b0 several points below the sawtooth-only bound, and it stays above the lower bound."""
    m = base_apomdp("user_study")
    base = PBVIConfig(n_beliefs=8, n_walkers=4, max_iter=4, sweeps=5, stall_iter=100)
    with_grid = solve_pomdp(m, base.replace(grid="auto", grid_sweeps=60))
    without = solve_pomdp(m, base.replace(grid=0))
    assert float(with_grid.upper) <= float(without.upper) - 4.0
    assert float(with_grid.upper) >= float(with_grid.lower)
    assert float(without.upper) >= float(without.lower)


def test_tiger_delayed_bounds_are_below_fib_and_above_the_optimum():
    cfg = PBVIConfig(upper_delay=4, grid=0)
    tb = _prepare(solver_inputs(_tiger(), cfg), cfg)
    b0 = tb.inp.b0[None]
    fib = float(jnp.max(b0 @ tb.Qf.T))
    u2, u3, u4 = (float(udelay.delayed_value(w, tb.inp.gamma, b0)[0]) for w in (tb.W, tb.W3, tb.W4))
    assert u4 >= SARSOP_TIGER_LOWER - 1e-3  # a policy's value: no upper bound is below it
    assert u4 <= u3 + 1e-4 and u3 <= u2 + 1e-4 and u2 <= fib - 1.0, (u4, u3, u2, fib)  # each tighter than FIB
    assert float(_start_value(tb, tb.inp.b0)) == pytest.approx(min(fib, u2, u3, u4), abs=1e-5)
    la = float(_lookahead(tb, b0, 2)[0])
    assert SARSOP_TIGER_LOWER - 1e-3 <= la <= u4 + 1e-4
    T, O, r, g = tb.inp.T, tb.inp.O, tb.r, float(tb.inp.gamma)  # the table in blocks of one later pair: the same
    whole, blocks = (udelay.delayed_table(T, O, r, g, tb.Qf, k=2, chunk_elems=c)[0] for c in (udelay.CHUNK_ELEMS, 1))
    np.testing.assert_allclose(np.asarray(blocks), np.asarray(whole), atol=1e-3)


def test_four_step_table_is_counted_and_refused_where_it_does_not_fit():
    """The user study's four-step table (2.9e8 values): the memory plan counts its build and refuses it, with its
    size, under a limit it does not fit; three steps fit there."""
    shape = (5, 12, 14)
    n, build, _ = udelay.delayed_bytes(12, 5, 14, 4)
    assert n == 12 * 70 ** 4 and build >= 3 * 4 * n
    with pytest.raises(MemoryLimitError, match=r"4-step delayed-state table has 2\.88e\+08 values"):
        plan_memory(PBVIConfig(upper_delay=4), shape, limit=2 << 30)
    plan = plan_memory(PBVIConfig(upper_delay=4), shape, limit=8 << 30)
    assert plan.estimate >= build
    assert plan_memory(PBVIConfig(upper_delay=3), shape, limit=2 << 30).estimate < 2 << 30


def test_delayed_bound_lowers_the_user_study_upper_bound_and_the_default_is_fib():
    assert PBVIConfig().upper_delay == 1  # PBVIConfig's default (the pipeline's solve) is FIB alone
    cfg = PBVIConfig(n_beliefs=8, grid=0, upper_delay="auto")
    tb = _prepare(solver_inputs(base_apomdp("user_study"), cfg), cfg)
    assert tb.W is not None and tb.W3 is None
    st = init(tb, jax.random.PRNGKey(0), cfg)
    fib_corners = np.asarray(jnp.max(tb.Qf, axis=0))
    assert fib_corners[0] == pytest.approx(161.52, abs=0.05)  # b0 is the corner of state 0
    assert float(st.upper) == pytest.approx(147.80, abs=0.05)  # the two-step table's value at b0
    assert float(st.upper) >= 139.1  # above the best lower bound found (fabric-solve, 300 CPU s: 139.115)
    assert (np.asarray(st.upper_corners) <= fib_corners - 10.0).all()
    with pytest.raises(ValueError, match="upper_delay=5"):
        PBVIConfig(upper_delay=5)
    with pytest.raises(ValueError, match="upper_lookahead=4"):
        PBVIConfig(upper_lookahead=4)


def test_the_solvers_programs_multiply_in_full_float32_on_every_backend():
    """TensorFloat-32 (JAX's float32 default on NVIDIA Ampere and later) would round the bounds' products to 10
    mantissa bits; the solver's jitted programs (here the one-model solve with the delayed-state tables) ask for
    full precision in every matrix product, which the lowered program records whatever the backend."""
    from fabric_jax.solvers.pbvi import batch_solver, solver_inputs

    cfg = PBVIConfig(n_beliefs=8, max_iter=3, upper_delay=3)
    inp = solver_inputs(_tiger(), cfg)
    text = batch_solver(cfg, map_fn=None).lower(inp, jax.random.PRNGKey(0)).as_text()
    dots = [ln for ln in text.splitlines() if "dot_general" in ln]
    assert dots and all("precision = [HIGHEST, HIGHEST]" in ln for ln in dots), dots[:3]


# --------------------------------------------------------------------------- the tree search below b0


def _search_args(tb):
    return (np.asarray(tb.inp.T), np.asarray(tb.inp.O), np.asarray(tb.r), float(tb.inp.gamma),
            np.asarray(tb.inp.b0), np.asarray(tb.Qf))


def _tables(tb):
    return [tuple(np.asarray(w, np.float64) for w in W) for W in (tb.W, tb.W3, tb.W4)]


def test_tree_reads_compose_into_the_delayed_value_and_the_pruned_read_is_the_same():
    """The search's reads of the k-step vectors (fabric_jax.solvers.tree_upper): the pruned, folded full read
    equals ``delayed_value`` at random beliefs, and the restricted reads (j = 1, 2 levels below an ancestor)
    compose into it level by level (the top recursion of the full read over their values), so their indexing
    of the later pairs is the table's."""
    from fabric_jax.solvers.tree_upper import FullReader, full_read, group_read

    cfg = PBVIConfig(upper_delay=4, grid=0)
    tb = _prepare(solver_inputs(_random_model(1), cfg), cfg)
    g, ws = float(tb.inp.gamma), _tables(tb)[2]
    A, S = tb.r.shape
    P = ws[1].shape[0]
    Z = P // A
    B = np.random.default_rng(3).dirichlet(np.full(S, 0.5), size=9)
    ref = np.asarray(udelay.delayed_value(tb.W4, tb.inp.gamma, jnp.asarray(B, tb.r.dtype)))
    np.testing.assert_allclose(full_read(ws, g, B), ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(FullReader(ws, g).read(B), full_read(ws, g, B), rtol=1e-12, atol=1e-10)
    for b in B[:3]:
        v1 = group_read(ws, g, b, 0, 1)  # (P,): first pairs
        top = np.max(b @ ws[0][0].T + g * v1.reshape(A, Z).sum(-1))
        assert top == pytest.approx(full_read(ws, g, b[None])[0], rel=1e-12)
        for p1 in (0, P - 1):
            v2 = group_read(ws, g, b, p1, 2)  # (P,): second pairs after p1
            assert v1[p1] == pytest.approx(np.max(b @ ws[1][p1].T + g * v2.reshape(A, Z).sum(-1)), rel=1e-12)
    with pytest.raises(ValueError, match="j=4"):
        group_read(ws, g, B[0], 0, 4)


def test_tree_search_bound_is_valid_below_its_start_and_never_rises_with_the_budget():
    """On Tiger and small random models: the search's root value lies between a long-run lower bound (SARSOP's on
    Tiger) and the informed bound it starts from (FIB min the delayed-state bounds at b0), falls with the node
    budget (never rises: the trace and budgets 60 < 400 < 2,000), and is below a two-level full lookahead once the
    budget covers it; its tree's lower value is a lower bound too. The same with the children of probability
    below 0.3 read in full only when they lead (fewer reads)."""
    from fabric_jax.solvers.tree_upper import search_upper

    cfg = PBVIConfig(upper_delay=4, grid=0)
    runs = [(_tiger(), SARSOP_TIGER_LOWER, None)]
    for seed in (0, 1):  # random 0: the tables are tight at b0 already (a read 1 % low would cross its lower bound)
        pol = _ref_policy(seed)
        runs.append((_random_model(seed), _ref_lower(seed), np.asarray(pol.alphas)[np.asarray(pol.valid)]))
    for m, ref, al in runs:
        tb = _prepare(solver_inputs(m, cfg), cfg)
        start = float(_start_value(tb, tb.inp.b0))
        la2 = float(_lookahead(tb, tb.inp.b0[None], 2)[0])
        ups = []
        for n in (60, 400, 2000):
            res = search_upper(*_search_args(tb), _tables(tb), al, max_nodes=n)
            assert res.start == pytest.approx(start, rel=1e-5, abs=1e-5)
            assert ref - 1e-4 * abs(ref) <= res.upper <= res.start, (m.name, n, res.upper, ref)
            assert res.lower <= ref + 1e-4 * abs(ref) and res.nodes <= n and res.crossed <= 1e-9
            tr = np.array(res.trace)
            assert (np.diff(tr[:, 2]) <= 0).all() and tr[-1, 2] == res.upper
            ups.append(res.upper)
        lazy = search_upper(*_search_args(tb), _tables(tb), al, max_nodes=2000, refine_min_prob=0.3)
        assert ref - 1e-4 * abs(ref) <= lazy.upper <= lazy.start and lazy.refined < res.refined, (m.name, lazy)
        assert ups[2] <= ups[1] <= ups[0], (m.name, ups)
        assert ups[2] < start - 1e-3 * abs(start) or start - ref < 1e-4 * abs(ref), (m.name, ups, start, ref)
        assert ups[2] <= la2 + 1e-5 * abs(la2), (m.name, ups[2], la2)
    with pytest.raises(ValueError, match="max_nodes=0"):
        search_upper(*_search_args(tb), _tables(tb), None, max_nodes=0)
    with pytest.raises(ValueError, match="refine_k=5"):
        search_upper(*_search_args(tb), _tables(tb), None, refine_k=5)


def test_upper_search_in_the_solve_keeps_the_lookahead_and_bad_values_are_refused_by_name(capsys):
    """A FIB-only solve (``upper="fib"``) with a two-level lookahead at b0 keeps that value through its iterations
    (b0's informed value is read once, in ``init``; the reported upper never rises); with ``upper_search`` the
    reported upper is min(that, the search's root): lower on a random model, still above the lower bound. The
    default config has the search off; bad values are refused by name (config, batch solve, ``fabric-solve``)."""
    from fabric_jax.solvers.cli import main
    from fabric_jax.solvers.pbvi import plan_inputs, solve_pomdp_batch, solve_searched

    m = _random_model(1)
    base = PBVIConfig(n_beliefs=8, max_iter=6, upper="fib", grid=0, upper_delay=2, upper_lookahead=2)
    tb = _prepare(solver_inputs(m, PBVIConfig(upper_delay=4, grid=0)), PBVIConfig(upper_delay=4, grid=0))
    la = float(_lookahead(tb._replace(W3=None, W4=None), tb.inp.b0[None], 2)[0])  # the two-step bound's lookahead
    assert la < float(_start_value(tb._replace(W3=None, W4=None), tb.inp.b0)) - 1e-3
    kept, none = solve_searched(solver_inputs(m, base), plan_inputs(base, solver_inputs(m, base), 1).config,
                                jax.random.PRNGKey(0))  # the search off: the solve's program alone
    assert none is None and float(kept.upper) == pytest.approx(la, abs=1e-5) and int(kept.iterations) == 6
    searched = solve_pomdp(m, base.replace(upper_search=600))  # the same program, then the search
    assert float(searched.lower) == float(kept.lower)
    assert float(searched.lower) <= float(searched.upper) < float(kept.upper) - 1e-3
    assert PBVIConfig().upper_search == 0 and PBVIConfig().upper_search_time is None
    for bad in (-1, True, 2.5, "10"):
        with pytest.raises(ValueError, match="upper_search="):
            PBVIConfig(upper_search=bad)
    for bad in (0, -1.0, float("inf"), True):
        with pytest.raises(ValueError, match="upper_search_time="):
            PBVIConfig(upper_search_time=bad)
    with pytest.raises(ValueError, match="upper_search=5"):
        solve_pomdp_batch(m, PBVIConfig(upper_search=5))
    for argv, what in ((["--upper-search", "-3"], "--upper-search -3"),
                       (["--upper-search-time", "5"], "--upper-search-time 5.0 needs --upper-search"),
                       (["--upper-search", "10", "--upper-search-time", "0"], "--upper-search-time 0.0")):
        assert main(["no_such_model.pomdp", *argv]) == 2
        assert what in capsys.readouterr().err
