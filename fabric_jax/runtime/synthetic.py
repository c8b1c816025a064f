"""Synthetic exports of the user-study sizes, for tests, benchmarks and trying the CLI.

The tables are random (stochastic rows, the user-study shapes: 12 states, 5 actions,
14 observation classes, 9 raw observables) and the policies are random alpha vectors:
they exercise the artefact format and the runtime, they are not solved models.
numpy only.
"""

from __future__ import annotations

import types
from pathlib import Path

import numpy as np

from fabric_jax.vocab import OBSERVABLES, ROBOT_ACTIONS

__all__ = ["OBSERVABLES", "ACTIONS", "random_library_entry", "random_abps", "random_coding", "write_random_export"]

#: The robot actions of the synthetic models (the A-POMDP order).
ACTIONS = ROBOT_ACTIONS


def _stoch(rng, shape, sparsity=0.3):
    x = rng.gamma(1.0, size=shape) * (rng.random(shape) > sparsity)
    x[..., 0] += 1e-3  # no empty row
    return x / x.sum(-1, keepdims=True)


def random_library_entry(rng, name, n_states=12, n_actions=5, n_obs=14, n_vectors=40):
    """(name, model, policy) with random tables, as SimpleNamespaces with the POMDP/Policy fields."""
    model = types.SimpleNamespace(
        T=_stoch(rng, (n_actions, n_states, n_states)), O=_stoch(rng, (n_actions, n_states, n_obs), 0.0),
        R=rng.normal(size=(n_actions, n_states, n_states)), gamma=np.float64(0.98),
        b0=_stoch(rng, (n_states,), 0.0), states=tuple(f"s{i}" for i in range(n_states)),
        actions=ACTIONS[:n_actions] if n_actions <= len(ACTIONS) else tuple(f"a{i}" for i in range(n_actions)),
        observations=tuple(f"z{i}" for i in range(n_obs)), name=f"{name}-model",
    )
    valid = np.ones(n_vectors, bool)
    valid[-3:] = False
    policy = types.SimpleNamespace(
        alphas=rng.normal(size=(n_vectors, n_states)), actions=rng.integers(0, n_actions, n_vectors).astype(np.int32),
        valid=valid, lower=np.float64(-1.0), upper=np.float64(1.0), iterations=np.int32(10),
        converged=np.bool_(True), action_names=model.actions,
    )
    return name, model, policy


def random_abps(rng, names, n_types=16, n_codes=64):
    return {
        "mu": rng.normal(size=(n_types, len(names))) * 5,
        "sigma": rng.uniform(0.5, 2.0, size=(n_types, len(names))),
        "obs_log_probs": np.log(_stoch(rng, (len(names), n_types, n_codes), 0.0)),
        "type_names": [f"type{t:02d}" for t in range(n_types)],
        "policy_names": list(names),
        "hazard": 0.05,
    }


def random_coding(n_obs=14, n_codes=64):
    """Deterministic tables: class = code mod n_obs, ABPS code = low 6 bits."""
    codes = np.arange(2 ** len(OBSERVABLES))
    return {"observables": list(OBSERVABLES), "class_of_code": codes % n_obs, "abps_code_of_code": codes % n_codes}


def write_random_export(out_dir, seed=0, n_policies=4, n_types=16, n_vectors=40, overwrite=False) -> Path:
    from fabric_jax.artifacts import export_artifacts

    rng = np.random.default_rng(seed)
    lib = [random_library_entry(rng, f"pi{i:02d}", n_vectors=n_vectors) for i in range(n_policies)]
    return export_artifacts(
        out_dir, library=lib, abps=random_abps(rng, [n for n, _, _ in lib], n_types), coding=random_coding(),
        config={"synthetic": True, "seed": seed}, overwrite=overwrite,
    )
