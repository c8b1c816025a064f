"""SparsePOMDP: generated without dense (A, S, S) tables, solved from its lists like the dense model, refused
clearly (before allocating) where the memory limit is too small; the memory plan's policy-compaction term."""

import functools

import jax
import numpy as np
import pytest

from fabric_jax.models.generators import random_sparse, rock_sample
from fabric_jax.models.pomdp import ModelError, SparsePOMDP, check, sparsify
from fabric_jax.solvers import cli
from fabric_jax.solvers.pbvi import (MemoryLimitError, PBVIConfig, finish, init, plan_inputs, prepare, solve_pomdp,
                                     solver_inputs)
from tests.memory import traced_peak

SMALL = PBVIConfig(n_beliefs=16, max_iter=8, n_walkers=4, sweeps=5, stall_iter=100)


def test_sparse_generators_are_the_dense_models():
    for sparse, dense in ((rock_sample(3, 2, sparse=True), rock_sample(3, 2)),
                          (random_sparse(30, 3, 4, nnz_t=3, seed=2, sparse=True), random_sparse(30, 3, 4, nnz_t=3, seed=2))):
        assert isinstance(sparse, SparsePOMDP) and check(sparse) is sparse
        back = sparse.to_dense()
        for f in ("T", "O", "b0", "gamma"):
            np.testing.assert_array_equal(getattr(back, f), getattr(dense, f))
        np.testing.assert_allclose((back.T * back.R).sum(-1), (dense.T * dense.R).sum(-1), atol=1e-12)
        assert back.states == dense.states and back.actions == dense.actions and back.name == dense.name
        again = sparsify(dense).to_dense()
        np.testing.assert_array_equal(again.T, dense.T)


def test_sparse_model_validation_names_the_bad_entry():
    m = rock_sample(2, 1, sparse=True)
    bad_idx = np.array(m.succ_idx)
    bad_idx[4, 3, 0] = m.n_states
    with pytest.raises(ModelError, match=r"succ_idx\[a=sample, s=x1y0_G\]: successor 10 out of range"):
        check(m.replace(succ_idx=bad_idx))
    bad_val = np.array(m.succ_val)
    bad_val[0, 2, 0] = 0.5
    with pytest.raises(ModelError, match=r"succ_val\[a=north, s=x1y0_B\]: row sums to 0.5"):
        check(m.replace(succ_val=bad_val))


def test_sparse_model_inputs_and_tables_match_the_dense_ones():
    sp = random_sparse(40, 3, 4, nnz_t=3, nnz_o=2, seed=1, sparse=True)
    ins = solver_inputs(sp, SMALL)
    ind = solver_inputs(sp.to_dense(), SMALL.replace(sparse=False))
    assert ins.T is None and ins.R is None and ins.sparse and ins.r.shape == (3, 40)

    def dense_of(idx, val):  # the lists scattered back: (A, rows, cols)
        out = np.zeros((3, 40, 40))
        np.add.at(out, (np.arange(3)[:, None, None], np.arange(40)[None, :, None], idx), val)
        return out

    np.testing.assert_allclose(dense_of(ins.succ_idx, ins.succ_val), ind.T, rtol=1e-6)
    np.testing.assert_allclose(dense_of(ins.pred_idx, ins.pred_val), np.swapaxes(ind.T, -1, -2), rtol=1e-6)
    ts = jax.jit(functools.partial(prepare, config=SMALL))(ins)
    td = jax.jit(functools.partial(prepare, config=SMALL))(ind)
    np.testing.assert_allclose(np.asarray(ts.r), np.asarray(td.r), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ts.Qf), np.asarray(td.Qf), rtol=1e-5)
    # blind policies iterated from below: the exact (LU) values to float tolerance, never above them
    np.testing.assert_allclose(np.asarray(ts.blind), np.asarray(td.blind), rtol=1e-4, atol=1e-4)
    assert np.all(np.asarray(ts.blind) <= np.asarray(td.blind) + 1e-4)


def test_sparse_model_solves_to_the_dense_bounds():
    sp = rock_sample(2, 1, sparse=True)
    ps = solve_pomdp(sp, SMALL)
    pd = solve_pomdp(sp.to_dense(), SMALL.replace(sparse=True))
    assert ps.action_names == pd.action_names
    assert float(ps.lower) == pytest.approx(float(pd.lower), rel=1e-4, abs=1e-4)
    assert float(ps.upper) == pytest.approx(float(pd.upper), rel=1e-4, abs=1e-4)
    assert int(ps.iterations) == int(pd.iterations) and float(ps.lower) <= float(ps.upper) + 1e-5


def test_rocksample_7_8_is_refused_before_allocating_with_the_estimate(capsys):
    with traced_peak() as peak:
        rc = cli.main(["generator:rock_sample:n=7,k=8", "--belief-points", "4096", "--memory-limit", "64MiB"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "memory limit 64 MiB" in err and "S=12800" in err and "belief-points" in err
    # the dense T and R of RockSample(7,8) alone would take 2 * 13 * 12800^2 * 8 bytes = 34 GB
    assert peak[0] < 300 * 2**20


def test_generator_specs_are_checked():
    assert cli.generated_model("generator:rock_sample:n=3,k=2").n_states == 10 * 4
    for spec, msg in (("generator:rocks", "NAME one of tag, rock_sample"), ("generator:rock_sample:n", "not key=value"),
                      ("generator:rock_sample:n=x", "expected a number"), ("generator:rock_sample:m=3", "m")):
        with pytest.raises(ValueError, match=msg):
            cli.generated_model(spec)


def test_memory_plan_bounds_the_compiled_policy_compaction():
    """finish()'s duplicate detection over K = beliefs + actions vectors runs in blocks of rows: with the backups
    chunked down to one belief it is the largest buffer; the plan bounds what XLA allocates for it, and that is
    below the unblocked (K, K) masks (float compare and bools, ~(4 + 1) K^2: 11.8 MB here)."""
    m = random_sparse(6, 2, 3, seed=0)
    cfg = PBVIConfig(n_beliefs=1536, chunk=1, upper_chunk=1, sweep_chunk=1, n_walkers=2)
    inp = solver_inputs(m, cfg)
    plan = plan_inputs(cfg, inp)
    c = plan.config
    tb = jax.eval_shape(functools.partial(prepare, config=c), inp)
    st = jax.eval_shape(functools.partial(init, config=c), tb, jax.random.PRNGKey(0))
    ma = jax.jit(functools.partial(finish, config=c)).lower(tb, st).compile().memory_analysis()
    measured = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
    K = c.n_beliefs + 2
    assert 2**20 < measured < 5 * K * K
    assert plan.terms["policy compaction"] >= ma.temp_size_in_bytes
    assert plan.estimate >= measured


def test_factored_pomdpx_reads_into_the_same_sparse_model():
    from fabric_jax.models.generators import rock_sample_pomdpx
    from fabric_jax.models.pomdpx import parse_pomdpx

    text = rock_sample_pomdpx(3, 2)
    flat = parse_pomdpx(text, "rs.pomdpx", sparse=False)
    sp = parse_pomdpx(text, "rs.pomdpx", sparse=True)
    assert isinstance(sp, SparsePOMDP) and sp.succ_idx.shape == (7, 40, 1) and check(sp) is sp
    back = sp.to_dense()
    for f in ("T", "O", "b0"):
        np.testing.assert_array_equal(getattr(back, f), getattr(flat, f))
    np.testing.assert_allclose(np.asarray(sp.r), (flat.T * flat.R).sum(-1), atol=1e-12)
    assert (sp.states, sp.observations, sp.actions) == (flat.states, flat.observations, flat.actions)
    # a state CPT with a current-slice parent cannot become successor lists: refused, naming the variable
    bad = text.replace("<Parent>action_robot robot_0 rock0_0</Parent>", "<Parent>action_robot robot_1 rock0_0</Parent>")
    with pytest.raises(ValueError, match=r"rs\.pomdpx:\d+: .*rock0_1 has current-slice parents robot_1"):
        parse_pomdpx(bad, "rs.pomdpx", sparse=True)



# (model, config, models at once): sparse lists with the sawtooth chunked by a tight limit, a dense T with the
# Freudenthal grid, a vmapped batch with FIB (the pipeline's library solve)
_LOOP_CASES = {
    "sparse-chunked": (lambda: rock_sample(3, 3, sparse=True), PBVIConfig(n_beliefs=64, memory_limit=4e6), 1),
    "dense-grid": ("user", PBVIConfig(n_beliefs=32, memory_limit=2e9), 1),
    "batch-fib": (None, PBVIConfig(n_beliefs=32, upper="fib", n_alphas=48, memory_limit=2e9), 2),
    "sparse-trials": (lambda: rock_sample(3, 3, sparse=True),
                      PBVIConfig(n_beliefs=64, expansion="trials", grid=0, memory_limit=4e6), 1),
}

LOOP_FACTOR = 2.5  # the estimate may be this many times XLA's figure, no more (measured: 1.35-1.85 on these)


@pytest.mark.parametrize("case", sorted(_LOOP_CASES))
def test_memory_estimate_bounds_the_compiled_solve_loop(case):
    """The plan's estimate bounds what XLA allocates for the whole compiled solve (prepare, the while-loop of
    steps with its carried state, finish: solve_anytime's loop chunk is the same loop) and is not loose beyond
    LOOP_FACTOR. Before, it covered one step only: the loop held ~2.5x that (RockSample(7,8): 1,365 MiB vs an
    estimate of 526), from the CPU's library fusions materialising the sparse gathers, and (K, K, S) / (N, S, S)
    blocks in the policy compaction and grid tables."""
    from fabric_jax.models.library import user_study_apomdp
    from fabric_jax.models.perturb import perturb_batch
    from fabric_jax.solvers.pbvi import batch_solver

    make, cfg, n = _LOOP_CASES[case]
    if n > 1:
        models = perturb_batch(jax.random.PRNGKey(0), user_study_apomdp(), n)
        inp = solver_inputs(models, cfg)
        plan = plan_inputs(cfg, inp, n)
        compiled = batch_solver(plan.config).lower(inp, jax.random.split(jax.random.PRNGKey(0), n)).compile()
    else:
        inp = solver_inputs(user_study_apomdp() if make == "user" else make(), cfg)
        plan = plan_inputs(cfg, inp)
        compiled = batch_solver(plan.config, None).lower(inp, jax.random.PRNGKey(0)).compile()
    ma = compiled.memory_analysis()
    measured = ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
    assert plan.estimate <= plan.limit
    assert measured <= plan.estimate <= LOOP_FACTOR * measured, (case, measured, plan.estimate, plan.terms)
