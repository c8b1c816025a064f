"""Stage artefacts of the offline pipeline as versioned files: the policy library and the ABPS models.

One writer and one reader each, with a schema version and load-time validation, so a stage
never reads another stage's output by loose keys:

- ``save_library(path, library)`` / ``load_library(path)``: a ``Library`` as one ``.npz``
  (stacked models and policies, names, kinds, observation alphabet); the robot controllers
  are rebuilt on load.
- ``ABPSModels`` (performance model, observation model, the types and policies they index)
  with ``save_abps_models`` / ``load_abps_models``.

Errors (``StoreError``) name the file and the field.
"""

from __future__ import annotations

import dataclasses
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["StoreError", "ABPSModels", "save_library", "load_library", "save_abps_models", "load_abps_models",
           "LIBRARY_SCHEMA", "ABPS_MODELS_SCHEMA"]

LIBRARY_SCHEMA = 1
ABPS_MODELS_SCHEMA = 1

_MODEL_FIELDS = ("T", "O", "R", "gamma", "b0")
_POLICY_FIELDS = ("alphas", "actions", "valid", "lower", "upper", "iterations", "converged")


class StoreError(ValueError):
    """A stage artefact is missing, corrupt or of another schema; the message names the file and field."""


def _read(path: Path, kind: str, schema: int) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise StoreError(f"{path}: {kind} file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise StoreError(f"{path}: not a readable {kind} file ({type(e).__name__}: {e})") from None
    if "schema" not in arrays:
        raise StoreError(f"{path}: field 'schema' missing (not a {kind} file, or written by an older version)")
    got = int(np.asarray(arrays["schema"]))
    if got != schema:
        raise StoreError(f"{path}: field 'schema' is {got}, this version reads {kind} schema {schema}")
    return arrays


def _need(arrays: dict, path: Path, *fields: str) -> None:
    missing = [f for f in fields if f not in arrays]
    if missing:
        raise StoreError(f"{path}: field(s) {missing} missing")


def _write(path: Path, arrays: dict[str, Any]) -> None:
    """Write atomically (a temporary file renamed over the target)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})
    tmp.replace(path)


# --------------------------------------------------------------------------- library


def save_library(path, library) -> None:
    """A ``fabric_jax.abps.library.Library`` as one npz (stacked arrays, names, kinds, metadata)."""
    m, p = library.models, library.policies
    arrays: dict[str, Any] = {f"model.{f}": np.asarray(getattr(m, f)) for f in _MODEL_FIELDS}
    arrays.update({f"policy.{f}": np.asarray(getattr(p, f)) for f in _POLICY_FIELDS})
    arrays.update(schema=LIBRARY_SCHEMA, names=np.asarray(library.names), kinds=np.asarray(library.kinds),
                  obs_model=np.asarray(library.obs_model), states=np.asarray(m.states),
                  actions=np.asarray(m.actions), observations=np.asarray(m.observations),
                  reactive_time_limit=np.asarray(library.robot_policies.reactive_time_limit),
                  reactive_rules=np.asarray(library.robot_policies.reactive_rules, np.int32))
    _write(path, arrays)


def load_library(path, report=None):
    """Inverse of ``save_library``: a validated ``Library`` (controllers rebuilt from models, policies, kinds)."""
    import jax.numpy as jnp
    import pandas as pd

    from fabric_jax.abps.library import Library, LibraryError, check_library
    from fabric_jax.models.pomdp import POMDP, stack
    from fabric_jax.sim import controllers as ctl
    from fabric_jax.solvers.policy import Policy
    from fabric_jax.struct import take

    path = Path(path)
    z = _read(path, "library", LIBRARY_SCHEMA)
    _need(z, path, *(f"model.{f}" for f in _MODEL_FIELDS), *(f"policy.{f}" for f in _POLICY_FIELDS), "names",
          "kinds", "obs_model", "states", "actions", "observations", "reactive_time_limit")
    names = tuple(str(s) for s in z["names"])
    n = len(names)
    for f in (*(f"model.{f}" for f in _MODEL_FIELDS), *(f"policy.{f}" for f in _POLICY_FIELDS), "kinds",
              "reactive_time_limit"):
        if np.shape(z[f])[:1] != (n,):
            raise StoreError(f"{path}: field '{f}' has shape {np.shape(z[f])}, expected a leading axis of {n} "
                             f"(one per name)")
    meta = dict(states=tuple(map(str, z["states"])), actions=tuple(map(str, z["actions"])),
                observations=tuple(map(str, z["observations"])))
    kinds = np.asarray(z["kinds"], np.int32)
    unknown = sorted(set(kinds.tolist()) - {ctl.APOMDP, ctl.REACTIVE, ctl.NONE})
    if unknown:
        raise StoreError(f"{path}: field 'kinds' has unknown controller kinds {unknown}")
    try:
        models = POMDP(**{f: jnp.asarray(z[f"model.{f}"]) for f in _MODEL_FIELDS}, name="library", **meta)
        policies = Policy(**{f: jnp.asarray(z[f"policy.{f}"]) for f in _POLICY_FIELDS})
        rtl = np.asarray(z["reactive_time_limit"], np.float32)
        # stores written before the field had the triggers only
        rules = np.asarray(z["reactive_rules"], np.int32) if "reactive_rules" in z else np.zeros(n, np.int32)
        if rules.shape != (n,):
            raise StoreError(f"{path}: field 'reactive_rules' has shape {rules.shape}, expected ({n},)")
        # entries sliced and stacked on the host (numpy): no eager gather / stack programs to compile per leaf
        rps = stack([ctl.make_robot_policy(int(kinds[i]), take(models, i), take(policies, i), float(rtl[i]),
                                           int(rules[i]))
                     for i in range(n)], host=True)
        lib = Library(names=names, robot_policies=rps, models=models, policies=policies, kinds=kinds,
                      obs_model=str(z["obs_model"]), report=pd.DataFrame() if report is None else report)
        check_library(lib)
    except (LibraryError, ValueError, TypeError) as e:
        raise StoreError(f"{path}: {e}") from None
    return lib


# --------------------------------------------------------------------------- ABPS models


@dataclasses.dataclass(frozen=True)
class ABPSModels:
    """The ABPS models of a library against the known types (host arrays).

    mu, sigma: (n_types, n_policies) performance model (utility units); obs_log_probs:
    (n_policies, n_types, n_codes) natural-log observation model; type_names (n_types,),
    policy_names (n_policies,); traits: (n_types, 4) or (n_types, 0); kind: "gaussian" | "ecdf";
    obs_code: the ABPS observation code ("code6" | "code9"); samples (n_types, n_policies, n_max)
    and counts (n_types, n_policies) for the ECDF model, else None.
    """

    mu: np.ndarray
    sigma: np.ndarray
    obs_log_probs: np.ndarray
    type_names: tuple[str, ...]
    policy_names: tuple[str, ...]
    traits: np.ndarray
    kind: str = "gaussian"
    obs_code: str = "code6"
    samples: np.ndarray | None = None
    counts: np.ndarray | None = None

    def performance(self):
        """The ``PerformanceModel`` (P(U | tau, pi))."""
        from fabric_jax.abps.performance import PerformanceModel

        return PerformanceModel(mu=self.mu, sigma=self.sigma, samples=self.samples, counts=self.counts, kind=self.kind)

    def observation(self):
        """The ``ObservationModel`` (log P(code | tau, pi))."""
        from fabric_jax.abps.observation_model import ObservationModel

        return ObservationModel(log_probs=self.obs_log_probs)

    def validate(self, source: str = "ABPSModels") -> None:
        """Shapes agree with the names, sigma > 0, no NaN; raises ``StoreError`` naming the field."""
        nt, npol = len(self.type_names), len(self.policy_names)

        def bad(field, msg):
            raise StoreError(f"{source}: field '{field}': {msg}")

        for f, shape in (("mu", (nt, npol)), ("sigma", (nt, npol))):
            if np.shape(getattr(self, f)) != shape:
                bad(f, f"shape {np.shape(getattr(self, f))}, expected {shape} (types x policies)")
        if np.ndim(self.obs_log_probs) != 3 or np.shape(self.obs_log_probs)[:2] != (npol, nt):
            bad("obs_log_probs", f"shape {np.shape(self.obs_log_probs)}, expected ({npol}, {nt}, n_codes)")
        if np.shape(self.traits)[:1] != (nt,):
            bad("traits", f"shape {np.shape(self.traits)}, expected a leading axis of {nt}")
        for f in ("mu", "sigma"):
            if not np.all(np.isfinite(getattr(self, f))):
                bad(f, "has non-finite values")
        if np.any(np.isnan(self.obs_log_probs)):
            bad("obs_log_probs", "has NaN values")
        if np.any(np.asarray(self.sigma) <= 0):
            bad("sigma", "must be > 0")
        if self.kind not in ("gaussian", "ecdf"):
            bad("kind", f"unknown {self.kind!r} (expected 'gaussian' or 'ecdf')")
        if self.kind == "ecdf" and (self.samples is None or self.counts is None):
            bad("samples", "the ECDF model needs samples and counts")


def save_abps_models(path, models: ABPSModels) -> None:
    """Write ``models`` (validated first) as one npz."""
    models.validate(str(path))
    arrays: dict[str, Any] = dict(schema=ABPS_MODELS_SCHEMA, mu=models.mu, sigma=models.sigma,
                                  obs_log_probs=models.obs_log_probs, type_names=np.asarray(models.type_names),
                                  policy_names=np.asarray(models.policy_names), traits=models.traits,
                                  kind=np.asarray(models.kind), obs_code=np.asarray(models.obs_code))
    if models.samples is not None:
        arrays.update(samples=models.samples, counts=models.counts)
    _write(path, arrays)


def load_abps_models(path) -> ABPSModels:
    """Inverse of ``save_abps_models``, validated."""
    path = Path(path)
    z = _read(path, "ABPS models", ABPS_MODELS_SCHEMA)
    _need(z, path, "mu", "sigma", "obs_log_probs", "type_names", "policy_names", "traits", "kind", "obs_code")
    m = ABPSModels(mu=np.asarray(z["mu"]), sigma=np.asarray(z["sigma"]), obs_log_probs=np.asarray(z["obs_log_probs"]),
                   type_names=tuple(str(t) for t in z["type_names"]),
                   policy_names=tuple(str(p) for p in z["policy_names"]), traits=np.asarray(z["traits"]),
                   kind=str(z["kind"]), obs_code=str(z["obs_code"]), samples=z.get("samples"), counts=z.get("counts"))
    m.validate(str(path))
    return m
