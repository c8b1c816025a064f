"""PBVI at scale: the public kernels over PBVIState, sparse T, the memory plan, growth, the generators."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.models.generators import TAG_CELLS, random_sparse, rock_sample, tag
from fabric_jax.models.pomdp import check
from fabric_jax.solvers.pbvi import (MemoryLimitError, PBVIConfig, PBVIState, finish, grow_state, init, is_finished, plan_inputs,
                                     plan_memory, prepare, solve_kernel, solve_pomdp, solver_inputs, step)

SMALL = PBVIConfig(n_beliefs=16, max_iter=6, n_walkers=4, sweeps=5, stall_iter=100)


@pytest.fixture(scope="module")
def rs21():
    return rock_sample(2, 1)


def _jit(fn, cfg):
    return jax.jit(functools.partial(fn, config=cfg))


def test_init_step_finish_equal_the_whole_solve(rs21):
    inp = solver_inputs(rs21, SMALL)
    key = jax.random.PRNGKey(4)
    whole = jax.jit(functools.partial(solve_kernel, config=SMALL))(inp, key)
    tb = _jit(prepare, SMALL)(inp)
    st = _jit(init, SMALL)(tb, key)
    assert isinstance(st, PBVIState) and int(st.iteration) == 0 and int(st.n_filled) == 1
    stepper = _jit(step, SMALL)
    i = 0
    while i < SMALL.max_iter and not bool(is_finished(st, SMALL)):  # what run's while_loop does
        st = stepper(tb, st)
        i += 1
        assert int(st.iteration) == i
        assert float(st.lower) <= float(st.upper) + 1e-5
    pol = _jit(finish, SMALL)(tb, st)
    for f in ("lower", "upper", "iterations"):
        np.testing.assert_allclose(np.asarray(getattr(pol, f)), np.asarray(getattr(whole, f)), rtol=1e-5)
    assert int(st.n_filled) > 1  # expansion added beliefs


def test_grown_state_keeps_its_policy_and_continues(rs21):
    inp = solver_inputs(rs21, SMALL)
    tb = _jit(prepare, SMALL)(inp)
    st = _jit(init, SMALL)(tb, jax.random.PRNGKey(0))
    for _ in range(3):
        st = _jit(step, SMALL)(tb, st)
    big_cfg = SMALL.replace(n_beliefs=32)
    big = grow_state(st, 32)
    assert big.beliefs.shape == (32, rs21.n_states) and int(big.n_filled) == int(st.n_filled)
    # blind-vector successors moved past the new slots
    succ, new = np.asarray(st.successors), np.asarray(big.successors)[:16]
    np.testing.assert_array_equal(new, np.where(succ >= 16, succ + 16, succ))
    p_small, p_big = _jit(finish, SMALL)(tb, st), _jit(finish, big_cfg)(tb, big)
    assert float(p_big.lower) == pytest.approx(float(p_small.lower), abs=1e-5)
    nxt = _jit(step, big_cfg)(tb, big)
    assert float(nxt.lower) >= float(big.lower) - 1e-5 and float(nxt.upper) <= float(big.upper) + 1e-5
    with pytest.raises(ValueError, match="capacity"):
        grow_state(st, 8)


def test_sparse_transitions_give_the_dense_tables_and_bounds():
    m = random_sparse(40, 3, 4, nnz_t=3, nnz_o=2, seed=1)
    cfg = PBVIConfig(n_beliefs=16, max_iter=10, n_walkers=4, sweeps=5)
    ins = solver_inputs(m, cfg.replace(sparse=True))
    ind = solver_inputs(m, cfg.replace(sparse=False))
    assert ins.sparse and not ind.sparse and ins.succ_idx.shape == (3, 40, 3)
    ts, td = _jit(prepare, cfg)(ins), _jit(prepare, cfg)(ind)
    np.testing.assert_allclose(np.asarray(ts.Qf), np.asarray(td.Qf), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(ts.blind), np.asarray(td.blind), rtol=1e-5)
    ss, sd = _jit(init, cfg)(ts, jax.random.PRNGKey(0)), _jit(init, cfg)(td, jax.random.PRNGKey(0))
    ss, sd = _jit(step, cfg)(ts, ss), _jit(step, cfg)(td, sd)
    for f in ("alphas", "upper_points", "beliefs"):
        np.testing.assert_allclose(np.asarray(getattr(ss, f)), np.asarray(getattr(sd, f)), rtol=1e-5, atol=1e-5)
    # whole solves: argmax ties between equal vectors may pick other successors, so the policy graphs (and
    # the lower bounds after sweeps) can differ a little; both are bounds, so each brackets the other
    ps = solve_pomdp(m, cfg.replace(sparse=True))
    pd = solve_pomdp(m, cfg.replace(sparse=False))
    assert float(ps.lower) <= float(pd.upper) + 1e-4 and float(pd.lower) <= float(ps.upper) + 1e-4
    assert float(ps.lower) == pytest.approx(float(pd.lower), rel=0.05)


def test_sparse_anchors_keep_valid_bounds(rs21):
    """Sawtooth anchors cut to their largest entries skip the wider ones: bounds stay bounds."""
    exact = solve_pomdp(rs21, SMALL.replace(anchor_support=None, max_iter=15))
    cut = solve_pomdp(rs21, SMALL.replace(anchor_support=1, max_iter=15))
    assert float(cut.upper) >= float(exact.lower) - 1e-4
    assert float(exact.upper) >= float(cut.lower) - 1e-4
    assert float(cut.upper) >= float(exact.upper) - 1e-3  # fewer anchors: never tighter


def test_memory_plan_fits_tag_under_2_gb_and_refuses_clearly():
    m = tag()
    cfg = PBVIConfig(n_beliefs=256)
    inp = solver_inputs(m, cfg)
    assert inp.sparse  # Tag's rows have at most 5 successors
    plan = plan_inputs(cfg.replace(memory_limit=2e9), inp)
    assert plan.estimate <= 2e9 and plan.limit == int(2e9)
    # the plan's chunks are its own fixed point: planned again with them, the same chunks and the same estimate
    again = plan_inputs(plan.config, inp)
    assert (again.config.chunk, again.config.upper_chunk, again.config.sweep_chunk, again.estimate) == (
        plan.config.chunk, plan.config.upper_chunk, plan.config.sweep_chunk, plan.estimate)
    tight = plan_inputs(cfg.replace(memory_limit=3e8), inp)
    assert tight.estimate <= 3e8
    # on the CPU the open chunks are capped at a cache-sized working set; without that cap the limit sizes them
    free = plan_memory(cfg, (5, 870, 30), 1, (5, 30), limit=int(2e9), dense_t=True, working_set=False)
    free_tight = plan_memory(cfg, (5, 870, 30), 1, (5, 30), limit=int(3e8), dense_t=True, working_set=False)
    assert free_tight.config.chunk < free.config.chunk and free_tight.estimate <= 3e8 < free.estimate
    assert plan.config.chunk <= free.config.chunk and plan.estimate <= free.estimate
    with pytest.raises(MemoryLimitError, match="policy-graph sweeps"):  # a term no chunk bounds: refused, not run
        plan_inputs(cfg.replace(memory_limit=1e8), inp)
    with pytest.raises(MemoryLimitError, match=r"memory limit 48 MiB.*S=870.*belief-points"):
        plan_inputs(cfg.replace(memory_limit=48 * 2**20), inp)
    # dense, the sweeps gather whole (S, S) transition matrices per vector
    dense = plan_memory(cfg, (5, 870, 30), 1, (0, 0), limit=int(2e9))
    assert dense.terms["policy-graph sweeps"] > 5 * plan.terms["policy-graph sweeps"]
    with pytest.raises(MemoryLimitError, match="per model for 1000 models"):
        plan_memory(cfg, (5, 870, 30), 1000, (5, 30), limit=int(2e9))


def test_chunked_backups_give_the_unchunked_solve(rs21):
    whole = solve_pomdp(rs21, SMALL)
    chunked = solve_pomdp(rs21, SMALL.replace(chunk=3, upper_chunk=7, sweep_chunk=5))
    assert float(chunked.lower) == pytest.approx(float(whole.lower), rel=1e-5, abs=1e-5)
    assert float(chunked.upper) == pytest.approx(float(whole.upper), rel=1e-5, abs=1e-5)


def test_gap_sampling_keeps_bounds_ordered(rs21):
    p = solve_pomdp(rs21, SMALL.replace(obs_sampling="gap", max_iter=20))
    assert float(p.lower) <= float(p.upper) + 1e-5
    with pytest.raises(ValueError, match="obs_sampling"):
        PBVIConfig(obs_sampling="max")


def test_tag_generator_is_the_870_state_problem():
    m = tag()
    check(m)
    assert (m.n_states, m.n_actions, m.n_obs) == (870, 5, 30) and len(TAG_CELLS) == 29
    T, O, R = np.asarray(m.T), np.asarray(m.O), np.asarray(m.R)
    s = m.states.index("r3_o3")  # tag on the opponent's cell: +10, tagged
    assert R[4, s, 0] == 10.0 and T[4, s, m.states.index("r3_tagged")] == 1.0
    s = m.states.index("r0_o9")  # opponent at the right end of row 0, robot at the left end
    # it moves away along x (blocked: stays) or along y (level: 0.2 up, 0.2 would-be down stays)
    nxt = {m.states[j]: p for j, p in enumerate(T[2, s]) if p > 0}  # robot moves east to cell 1
    assert nxt == pytest.approx({"r1_o9": 0.8, "r1_o19": 0.2})
    assert O[0, m.states.index("r5_o5"), 29] == 1.0 and O[0, m.states.index("r5_o6"), 5] == 1.0
    assert float(np.asarray(m.b0).sum()) == pytest.approx(1.0) and np.asarray(m.b0)[m.states.index("r2_tagged")] == 0


def test_rock_sample_generator_rewards_and_sensor():
    m = rock_sample(2, 1, rocks=[(1, 0)])
    check(m)
    assert (m.n_states, m.n_actions, m.n_obs) == ((4 + 1) * 2, 6, 3)
    T, O, R = np.asarray(m.T), np.asarray(m.O), np.asarray(m.R)
    st = m.states
    good, bad = st.index("x1y0_G"), st.index("x1y0_B")
    assert R[4, good, 0] == 10.0 and R[4, bad, 0] == -10.0 and T[4, good, bad] == 1.0  # sampling spoils it
    assert R[4, st.index("x0y0_G"), 0] == -100.0
    assert T[2, good, st.index("exit_G")] == 1.0 and R[2, good, 0] == 10.0  # east from the last column exits
    assert O[5, good, 1] == pytest.approx(1.0) and O[5, st.index("x0y1_G"), 1] < O[5, st.index("x0y0_G"), 1]
    assert np.asarray(m.b0)[st.index("x0y1_G")] == 0.5  # robot at (0, n // 2)
    p = solve_pomdp(m, PBVIConfig(n_beliefs=16, max_iter=60))
    # check (cost 0), walk to the rock, sample if good, exit: about 0.5 * (10 * .95^2) + 10 * .95^3 ...
    assert 8.0 < float(p.lower) <= float(p.upper) + 1e-4 and float(p.upper) < 20.0


def test_random_sparse_generator_has_the_asked_sparsity():
    m = random_sparse(30, 2, 5, nnz_t=4, nnz_o=2, seed=3)
    check(m)
    assert ((np.asarray(m.T) > 0).sum(-1) == 4).all() and ((np.asarray(m.O) > 0).sum(-1) == 2).all()
    assert np.array_equal(np.asarray(random_sparse(30, 2, 5, 4, 2, seed=3).T), np.asarray(m.T))
    with pytest.raises(ValueError, match="nnz_t"):
        random_sparse(3, 1, 1, nnz_t=5)


def test_anytime_solve_grows_a_full_belief_set_and_converges(bench_dir):
    """Under a time limit there is no stall stop: a full belief set doubles (compiled beside the iterations) and
    the solve goes on (here until the gap closes, which 2 beliefs cannot do; the limit is far)."""
    from fabric_jax.models.io import load_model
    from fabric_jax.solvers.pbvi import solve_anytime

    m = load_model(bench_dir / "Tiger.pomdp")
    cfg = PBVIConfig(n_beliefs=2, max_iter=2**31 - 1, tol=1e-3, n_walkers=4, stall_iter=1)
    pol, info = solve_anytime(solver_inputs(m, cfg), cfg, jax.random.PRNGKey(0), time_limit=600.0)
    assert info.grown >= 1 and info.n_beliefs == 2 * 2 ** info.grown
    assert int(pol.iterations) > cfg.stall_iter  # a stall stop would have ended it at once
    assert bool(pol.converged)  # stopped by the gap, not by the clock or a stall
    assert abs(float(pol.lower) - 19.3711) <= 0.01 * 19.3711


class _StubClock:
    """A clock that advances ``tick`` seconds per reading, plus ``jumps[k]`` at its k-th reading: the solve's
    own readings are then its only time, so the deadline logic is tested without timing anything."""

    def __init__(self, tick=1.0, jumps=None):
        self.t, self.n, self.tick, self.jumps = 0.0, 0, tick, jumps or {}

    def __call__(self):
        self.t += self.tick + self.jumps.get(self.n, 0.0)
        self.n += 1
        return self.t


def test_anytime_deadline_counts_compiles_and_finish_on_a_stub_clock(rs21):
    """The time limit covers the whole call (compile, iterations, finish): on a clock that only the solve reads,
    the reported seconds stay within the limit plus the one reading after the last check, a longer limit runs
    more iterations, and a compile that alone takes longer than the limit leaves exactly one iteration."""
    from fabric_jax.solvers.pbvi import solve_anytime

    cfg = SMALL.replace(max_iter=10_000, tol=0.0, atol=0.0)
    inp = solver_inputs(rs21, cfg)
    iters = []
    for limit in (30.0, 60.0):
        pol, info = solve_anytime(inp, cfg, jax.random.PRNGKey(0), limit, grow=False, clock=_StubClock())
        assert info.compile_s + info.solve_s <= limit + 2.0
        assert not bool(pol.converged) and 1 <= int(pol.iterations) < cfg.max_iter
        iters.append(int(pol.iterations))
    assert iters[1] > iters[0]
    slow = _StubClock(jumps={2: 100.0})  # the compile readings span 100 s
    pol, info = solve_anytime(inp, cfg, jax.random.PRNGKey(0), 30.0, grow=False, clock=slow)
    assert int(pol.iterations) == 1 and info.compile_s > 30.0


def test_duplicate_detection_prefilter_gives_the_full_comparison(monkeypatch):
    """finish()'s duplicate detection for large K^2 S (candidates by 8 entries, the earliest 8 checked, every pair
    where that is not conclusive) marks the same vectors as comparing every pair: exact and near copies, groups
    larger than the candidates checked, invalid vectors, near misses."""
    from fabric_jax.solvers import pbvi

    rng = np.random.default_rng(1)
    base = rng.normal(size=(12, 40)).astype(np.float32) * 5
    al = base[rng.integers(0, 12, 90)]  # groups of ~7, some above 8
    al[::5] += 1e-8 * rng.normal(size=al[::5].shape).astype(np.float32)
    al[1::9, 3] += 1e-3  # near but no duplicate
    twins = np.repeat(base[:1], 10, axis=0)
    twins[:, 7] = 0.01 * np.arange(10)  # alike but at an entry of narrow spread: 9 candidates, none a duplicate
    al = np.concatenate([al, np.repeat(base[:1], 12, axis=0), twins])  # a group of 12+ copies; the fallback
    al[:, 7] = np.clip(al[:, 7], 0.0, 0.1)
    av = jnp.asarray(rng.random(al.shape[0]) > 0.1)
    al = jnp.asarray(al)
    monkeypatch.setattr(pbvi, "_COMPACT_ELEMS", 1 << 40)
    full = np.asarray(jax.jit(pbvi._duplicates)(al, av))
    monkeypatch.setattr(pbvi, "_COMPACT_ELEMS", 64)
    fast = np.asarray(jax.jit(pbvi._duplicates)(al, av))
    np.testing.assert_array_equal(fast, full)
    assert 40 < full.sum() < al.shape[0]


def test_local_backups_keep_bounds_ordered_and_deterministic(rs21):
    """backup_beliefs below the set size backs up b0, the walkers' slots and random slots only: the bounds stay
    ordered against the full solve's, and a seed gives the same result."""
    cfg = SMALL.replace(max_iter=12, backup_beliefs=6)
    inp = solver_inputs(rs21, cfg)
    run = jax.jit(functools.partial(solve_kernel, config=cfg))
    a, b = run(inp, jax.random.PRNGKey(3)), run(inp, jax.random.PRNGKey(3))
    ref = jax.jit(functools.partial(solve_kernel, config=SMALL.replace(max_iter=12)))(inp, jax.random.PRNGKey(3))
    assert float(a.lower) == float(b.lower) and float(a.upper) == float(b.upper)
    assert float(a.lower) <= float(ref.upper) + 1e-4 and float(ref.lower) <= float(a.upper) + 1e-4
    assert float(a.lower) <= float(a.upper) + 1e-4


@pytest.mark.parametrize("n_beliefs", [8, 4])  # 4: below _OBS_LIST_BELIEFS, the successor values dense
def test_observation_lists_give_the_dense_sweeps(n_beliefs):
    """Above 256 states, O rows with at most Z/4 non-zeros are kept as lists, and the lower backup and the
    policy-graph sweeps sum over those only: the same solve as the dense sums over every observation."""
    m = random_sparse(300, 2, 8, nnz_t=3, nnz_o=2, seed=5, sparse=True)
    cfg = PBVIConfig(n_beliefs=n_beliefs, max_iter=3, n_walkers=2, sweeps=3, upper="fib", stall_iter=100)
    inp = solver_inputs(m, cfg)
    assert inp.obs_idx.shape == (2, 300, 2)
    run = jax.jit(functools.partial(solve_kernel, config=cfg))
    a = run(inp, jax.random.PRNGKey(0))
    b = run(inp._replace(obs_idx=None, obs_val=None, obs_state=None, obs_prob=None), jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(a.alphas), np.asarray(b.alphas), rtol=1e-6, atol=1e-6)
    assert float(a.lower) == pytest.approx(float(b.lower), abs=1e-6)
