"""Stage artefacts (fabric_jax.abps.store): round trips, schema and field errors that name the file."""

import numpy as np
import pytest

from fabric_jax.abps.store import (ABPSModels, StoreError, load_abps_models, load_library, save_abps_models,
                                   save_library)
import pandas as pd

from fabric_jax.abps.library import Library
from fabric_jax.models.library import user_study_apomdp
from fabric_jax.models.pomdp import stack
from fabric_jax.sim import controllers as ctl
from tests.cheap_policy import controller_library, immediate_reward_policy


def cheap_library():
    kinds = (ctl.APOMDP, ctl.REACTIVE, ctl.NONE)
    m = user_study_apomdp()
    pol = immediate_reward_policy(m)
    return Library(names=("base", "reactive", "alone"), robot_policies=controller_library(kinds),
                   models=stack([m] * 3), policies=stack([pol] * 3), kinds=np.asarray(kinds, np.int32),
                   obs_model="user_study", report=pd.DataFrame())


def _models(nt=3, npol=2, nc=64, kind="gaussian"):
    rng = np.random.default_rng(0)
    lp = np.log(rng.dirichlet(np.ones(nc), size=(npol, nt)))
    extra = {}
    if kind == "ecdf":
        extra = dict(samples=np.sort(rng.normal(size=(nt, npol, 5)), -1), counts=np.full((nt, npol), 5, np.int32))
    return ABPSModels(mu=rng.normal(size=(nt, npol)), sigma=rng.uniform(0.5, 1, (nt, npol)), obs_log_probs=lp,
                      type_names=tuple(f"t{i}" for i in range(nt)), policy_names=tuple(f"p{i}" for i in range(npol)),
                      traits=rng.uniform(size=(nt, 4)), kind=kind, **extra)


@pytest.mark.parametrize("kind", ["gaussian", "ecdf"])
def test_abps_models_round_trip_keeps_every_field(tmp_path, kind):
    m = _models(kind=kind)
    save_abps_models(tmp_path / "models.npz", m)
    back = load_abps_models(tmp_path / "models.npz")
    assert back.type_names == m.type_names and back.policy_names == m.policy_names and back.kind == kind
    np.testing.assert_array_equal(back.mu, m.mu)
    np.testing.assert_array_equal(back.obs_log_probs, m.obs_log_probs)
    assert back.performance().kind == kind and back.observation().n_codes == 64
    if kind == "ecdf":
        np.testing.assert_array_equal(back.samples, m.samples)


def test_abps_models_with_wrong_shape_are_refused_naming_the_field(tmp_path):
    m = _models()
    bad = ABPSModels(**{**m.__dict__, "sigma": m.sigma[:, :1]})
    with pytest.raises(StoreError, match="field 'sigma'.*shape"):
        save_abps_models(tmp_path / "m.npz", bad)


def test_text_overwritten_models_file_names_the_file(tmp_path):
    f = tmp_path / "models.npz"
    f.write_text("not an npz")
    with pytest.raises(StoreError, match="models.npz: not a readable ABPS models file"):
        load_abps_models(f)


def test_npz_without_schema_or_of_another_schema_is_refused(tmp_path):
    np.savez(tmp_path / "a.npz", mu=np.zeros((1, 1)))
    with pytest.raises(StoreError, match="'schema' missing"):
        load_abps_models(tmp_path / "a.npz")
    np.savez(tmp_path / "b.npz", schema=99)
    with pytest.raises(StoreError, match="schema' is 99"):
        load_library(tmp_path / "b.npz")


def test_library_round_trip_rebuilds_the_same_controllers(tmp_path):
    lib = cheap_library()
    save_library(tmp_path / "library.npz", lib)
    back = load_library(tmp_path / "library.npz")
    assert back.names == lib.names and back.obs_model == lib.obs_model
    np.testing.assert_array_equal(back.kinds, lib.kinds)
    np.testing.assert_allclose(np.asarray(back.policies.alphas), np.asarray(lib.policies.alphas))
    np.testing.assert_array_equal(np.asarray(back.robot_policies.kind), np.asarray(lib.robot_policies.kind))


def test_library_with_a_missing_field_names_it(tmp_path):
    lib = cheap_library()
    save_library(tmp_path / "library.npz", lib)
    with np.load(tmp_path / "library.npz") as z:
        arrays = {k: z[k] for k in z.files if k != "policy.alphas"}
    np.savez(tmp_path / "cut.npz", **arrays)
    with pytest.raises(StoreError, match=r"cut.npz: field\(s\) \['policy.alphas'\] missing"):
        load_library(tmp_path / "cut.npz")
