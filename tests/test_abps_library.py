"""ABPS policy libraries: generation (named entries kept, K reached, reproducible, every candidate
explained), k-medoids, the published simulation library and types from POMDPX files, bad input."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.abps.library import (Library, LibraryError, check_library, generate_library, kmedoids,
                                     library_from_files, types_from_files)
from fabric_jax.humans.spec import HUMAN_STATES
from fabric_jax.models.library import user_study_apomdp
from fabric_jax.sim import controllers as ctl
from fabric_jax.sim.rollout import Scenario
from fabric_jax.solvers.policy import Policy

SC = Scenario(max_steps=24)
N, K, M = 6, 4, 3


def cheap_solve(models, key):
    """A valid alpha set per model (one vector per action: its expected immediate reward); bounds at b0.
    Not a solver: it keeps the library tests off the PBVI compile (PBVI has its own tests)."""

    def one(m):
        r = jnp.sum(m.T * m.R, -1)
        v = r @ m.b0
        A = r.shape[0]
        return Policy(alphas=r, actions=jnp.arange(A, dtype=jnp.int32), valid=jnp.ones(A, bool), lower=v.max(),
                      upper=v.max() + 1.0, iterations=jnp.int32(1), converged=jnp.bool_(True))

    return jax.vmap(one)(models)


def _gen(key, **kw):
    args = dict(n_candidates=N, n_eval_humans=M, eval_tasks=1, prune_fraction=0.34, k=K, scenario=SC,
                solve_fn=cheap_solve)
    args.update(kw)
    return generate_library(key, user_study_apomdp(), **args)


@pytest.fixture(scope="module")
def lib():
    return _gen(jax.random.key(0))


def test_generation_keeps_base_and_reactive_and_reaches_k(lib):
    assert lib.n_policies == K
    assert lib.names[0] == "base" and lib.names[-1] == "reactive"
    kinds = np.asarray(lib.kinds)
    assert kinds[0] == ctl.APOMDP and kinds[-1] == ctl.REACTIVE and np.all(kinds[1:-1] == ctl.APOMDP)
    np.testing.assert_array_equal(np.asarray(lib.robot_policies.kind), kinds)
    # the base entry is the unperturbed model
    np.testing.assert_allclose(np.asarray(lib.models.T[0]), np.asarray(user_study_apomdp().T), atol=1e-6)
    assert lib.obs_model == "user_study"
    check_library(lib)


def test_report_explains_every_candidate(lib):
    r = lib.report
    assert len(r) == N + 2 and list(r.candidate) == list(range(N + 2))
    assert r.reason.str.len().gt(0).all()
    assert set(r.name[r.kept]) == set(lib.names)
    assert r.kept.sum() == K
    n_pruned = int(np.floor(0.34 * N))
    assert r.pruned.sum() == n_pruned
    assert r[r.pruned].reason.str.startswith("pruned").all()
    # the pruned candidates are the worst by mean utility
    cand = r[r.source == "perturbed"]
    assert cand[cand.pruned].mean_utility.max() <= cand[~cand.pruned].mean_utility.min()
    # every survivor is in a cluster; one medoid per cluster is kept, the rest merged
    surv = cand[~cand.pruned]
    assert (surv.cluster >= 0).all() and surv.cluster.nunique() == K - 2
    assert surv.medoid.sum() == K - 2 and (surv.kept == surv.medoid).all()
    assert surv[~surv.medoid].reason.str.startswith("merged").all()
    assert r[r.source != "perturbed"].reason.str.contains("always kept").all()


def test_generation_is_reproducible_per_key(lib):
    again = _gen(jax.random.key(0))
    assert again.names == lib.names
    np.testing.assert_array_equal(again.report.mean_utility, lib.report.mean_utility)
    np.testing.assert_array_equal(np.asarray(again.models.T), np.asarray(lib.models.T))
    other = _gen(jax.random.key(1))
    assert not np.allclose(other.report.mean_utility[1:-1], lib.report.mean_utility[1:-1])


def test_side_by_side_evaluation_gives_the_sequential_utilities(lib):
    """Issue 19: the evaluation's tasks side by side (``rollout_pairs_parallel``: a few rounds instead of
    eval_tasks tasks in a row) give every (entry, human, task) utility of the sequential ``rollout``,
    and so the same library."""
    from fabric_jax.abps.library import evaluate_entries
    from fabric_jax.humans.model import sample_types

    humans = sample_types(jax.random.key(5), 4).traits
    sc = dataclasses.replace(SC, n_tasks=4, log_steps=False)
    # a raw uint32 key, as the pipeline's stage keys are (jax.random.PRNGKey)
    u_seq, i_seq = evaluate_entries(jax.random.PRNGKey(2), lib.robot_policies, humans, sc)
    u_par, i_par = evaluate_entries(jax.random.PRNGKey(2), lib.robot_policies, humans, sc, side_by_side=True)
    assert u_seq.shape == (K, 4, 4) and np.isfinite(u_seq).all() and np.ptp(u_seq) > 0
    assert i_seq["method"] == "sequential" and i_par["method"] == "side_by_side"
    assert i_par["settled"][-1] == K * 4 * 4 and 1 <= i_par["rounds"] <= 4
    np.testing.assert_array_equal(u_par, u_seq)


def test_event_evaluation_of_an_mjx_scenario_is_the_event_run(lib):
    """evaluation="event": an MJX run's candidates are evaluated on the event backend (no physics), here
    side by side: the library of the sequential event evaluation (the ``lib`` fixture)."""
    ev, info = _gen(jax.random.key(0), scenario=dataclasses.replace(SC, backend="mjx"), evaluation="event",
                    side_by_side=True, return_info=True)
    assert info["backend"] == "event" and info["evaluation"] == "event" and info["method"] == "side_by_side"
    assert info["tasks"] == (N + 2) * M and info["rounds"] == 1
    assert ev.names == lib.names
    np.testing.assert_array_equal(ev.report.mean_utility, lib.report.mean_utility)


def test_agglomerative_merge_also_reaches_k():
    lib = _gen(jax.random.key(0), cluster="agglomerative")
    assert lib.n_policies == K and lib.names[0] == "base" and lib.names[-1] == "reactive"


def test_nan_bound_candidates_are_dropped_and_reported():
    def nan_solve(models, key):
        p = cheap_solve(models, key)
        return p.replace(lower=p.lower.at[2].set(jnp.nan))  # candidate 1 (row 2: base is row 0)

    lib = _gen(jax.random.key(0), solve_fn=nan_solve, prune_fraction=0.0)
    r = lib.report
    assert r.loc[2, "reason"].startswith("invalid") and not r.loc[2, "kept"]
    assert "cand_0001" not in lib.names and lib.n_policies == K


@pytest.mark.parametrize("kw, msg", [
    (dict(k=2), "no room"),
    (dict(n_candidates=1), "cannot fill"),
    (dict(prune_fraction=1.0), "prune_fraction"),
    (dict(cluster="dbscan"), "cluster"),
    (dict(n_eval_humans=0), "n_eval_humans"),
    (dict(evaluation="gazebo"), "evaluation must be one of"),
])
def test_bad_generation_arguments_are_refused(kw, msg):
    with pytest.raises(LibraryError, match=msg):
        _gen(jax.random.key(0), **kw)


def test_library_with_nan_bound_or_mismatched_entries_is_refused(lib):
    bad = dataclasses.replace(lib, policies=lib.policies.replace(upper=lib.policies.upper.at[1].set(jnp.nan)))
    with pytest.raises(LibraryError, match=r"entry 1 .*NaN upper"):
        check_library(bad)
    with pytest.raises(LibraryError, match="leading axis"):
        check_library(dataclasses.replace(lib, names=lib.names[:-1]))
    with pytest.raises(LibraryError, match="duplicate"):
        check_library(dataclasses.replace(lib, names=("base",) * K))


def test_kmedoids_recovers_separated_clusters_deterministically():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    X = np.concatenate([c + rng.normal(0, 0.3, (8, 2)) for c in centres])
    med, lab = kmedoids(jax.random.key(3), X, 3)
    assert len(set(lab[:8])) == len(set(lab[8:16])) == len(set(lab[16:])) == 1
    assert len({lab[0], lab[8], lab[16]}) == 3
    assert np.all(lab[med] == np.arange(3))  # each medoid belongs to its own cluster
    med2, lab2 = kmedoids(jax.random.PRNGKey(3), X, 3)  # raw keys work the same
    np.testing.assert_array_equal(med, med2)
    np.testing.assert_array_equal(kmedoids(X=X, key=jax.random.key(3), k=30)[0], np.arange(24))
    with pytest.raises(ValueError, match="k must be"):
        kmedoids(jax.random.key(0), X, 0)


# --------------------------------------------------------------------------- from files

SIM_POLICIES = ["base"] + [f"policy{i}" for i in range(1, 13)] + ["reactive"]
SIM_TYPES = ["beginner_nontired_collaborative", "beginner_nontired_noncollaborative", "beginner_tired_collaborative",
             "beginner_tired_noncollaborative", "distracted_collaborative", "distracted_noncollaborative",
             "expert_nontired_collaborative", "expert_nontired_noncollaborative", "expert_tired_collaborative",
             "expert_tired_noncollaborative"]


@pytest.fixture(scope="module")
def sim_dir(reference_dir):
    return reference_dir / "robot_models" / "sim_library"


def test_published_simulation_library_of_14_policies(sim_dir):
    from fabric_jax.models.io import load_model

    paths = [sim_dir / f"{n}.pomdpx" for n in SIM_POLICIES]
    lib = library_from_files(paths, solve_fn=cheap_solve)
    assert isinstance(lib, Library) and lib.names == tuple(SIM_POLICIES)
    assert lib.obs_model == "simulation"
    kinds = np.asarray(lib.kinds)
    assert kinds[-1] == ctl.REACTIVE and np.all(kinds[:-1] == ctl.APOMDP)
    for i in (0, 5, 12):
        np.testing.assert_allclose(np.asarray(lib.models.T[i]), np.asarray(load_model(paths[i]).T), atol=1e-6)
        np.testing.assert_allclose(np.asarray(lib.models.O[i]), np.asarray(load_model(paths[i]).O), atol=1e-6)
    assert len(lib.report) == 14 and lib.report.kept.all()
    assert lib.report.reason.iloc[-1] == "given (reactive MDP)"


def test_published_simulation_types(reference_dir):
    d = reference_dir / "human_models" / "sim_types"
    types, names = types_from_files([d / f"{n}.POMDPx" for n in SIM_TYPES])
    assert names == tuple(SIM_TYPES)
    S = len(HUMAN_STATES)
    assert types.T.shape == (10, 5, S, S) and types.b0.shape == (10, S)
    np.testing.assert_allclose(np.asarray(types.T).sum(-1), 1.0, atol=1e-5)


def test_bad_library_and_type_files_are_refused(sim_dir, reference_dir):
    us = reference_dir / "robot_models" / "user_study" / "exp1_proactive.pomdpx"
    with pytest.raises(LibraryError, match="no files"):
        library_from_files([], solve_fn=cheap_solve)
    with pytest.raises(LibraryError, match=r"exp1_proactive.*shape"):
        library_from_files([sim_dir / "base.pomdpx", us], solve_fn=cheap_solve)
    with pytest.raises(LibraryError, match="no POMDP"):
        library_from_files([sim_dir / "reactive.pomdpx"], solve_fn=cheap_solve)
    with pytest.raises(LibraryError, match="no files"):
        types_from_files([])
    with pytest.raises(ValueError, match="fully observable MDP"):
        types_from_files([sim_dir / "base.pomdpx"])
    with pytest.raises(ValueError, match=r"typo\.POMDPx.*127"):
        types_from_files([reference_dir / "malformed" / "beginner_tired_collaborative_typo.POMDPx"])
