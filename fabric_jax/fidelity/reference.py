"""The original's trained ABPS models of the simulation study, shipped as data (the fidelity targets).

``reference_models()`` returns ``Reference``: the per-(type, policy) performance means and
standard deviations (``mu_model``, ``std_model`` [10 types x 14 policies], discounted task reward)
and the per-(policy, type) histograms of the 6-bit ABPS code (``observation_model``
[14 policies x 10 types x 64]) of ``abps/sim_exp4_7000t.mat`` of the original implementation
(cangorur/human_robot_collaboration, GPL-3.0; see ``data/README.md``). The numbers were
converted once by ``convert_mat`` into ``data/sim_exp4_7000t.json``; the product reads only that
file, never the ``.mat`` (scipy is needed only to convert).

Six of the 140 histogram rows (the reactive policy against types 4..9: the tired experts and the
four beginners) sum to 0.70..0.98 in the file; ``Reference.histograms`` renormalises them
(``renormalised`` lists them with their original sums), ``raw_histograms`` keeps the file's numbers.
"""

from __future__ import annotations

import dataclasses
import json
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from fabric_jax.vocab import ABPS_BITS

__all__ = ["Reference", "reference_models", "convert_mat", "load_reference_json", "ReferenceError",
           "DATA_FILE", "CODE6_BITS"]

DATA_FILE = "sim_exp4_7000t.json"
SCHEMA = "fabric_jax.fidelity_reference/1"
CODE6_BITS = ABPS_BITS  # bit i of the 6-bit code (the vocabulary's, re-exported for readers of the reference)


class ReferenceError(ValueError):
    """A reference file is unusable; the message names the file and field."""


@dataclasses.dataclass(frozen=True, eq=False)
class Reference:
    """The original's simulation-study models (numpy, float64).

    mu, std: (n_types, n_policies) mean / std of the discounted task reward;
    raw_histograms: (n_policies, n_types, 64) as in the file; histograms: rows renormalised to 1;
    type_names / policy_names: file stems without extension, in model order;
    renormalised: ((policy, type, original row sum), ...); source: provenance text.
    """

    mu: np.ndarray
    std: np.ndarray
    raw_histograms: np.ndarray
    histograms: np.ndarray
    type_names: tuple[str, ...]
    policy_names: tuple[str, ...]
    renormalised: tuple[tuple[int, int, float], ...]
    source: str

    @property
    def n_types(self) -> int:
        return int(self.mu.shape[0])

    @property
    def n_policies(self) -> int:
        return int(self.mu.shape[1])

    def type_index(self, name: str) -> int:
        return _index(self.type_names, name, "type")

    def policy_index(self, name: str) -> int:
        return _index(self.policy_names, name, "policy")


def _index(names, name, what):
    stem = _stem(name)
    if stem not in names:
        raise ReferenceError(f"reference: unknown {what} {name!r} (known: {list(names)})")
    return names.index(stem)


def _stem(name: str) -> str:
    s = str(name).strip()
    for ext in (".pomdpx", ".POMDPx", ".POMDPX"):
        if s.endswith(ext):
            return s[: -len(ext)]
    return s


def convert_mat(mat_path, out_path=None) -> dict:
    """Read the original's ``.mat`` (scipy) and return (and write to ``out_path``) the JSON dict.

    Numbers are kept at full float64 precision (``repr``), names as file stems.
    """
    import scipy.io

    p = Path(mat_path)
    try:
        d = scipy.io.loadmat(str(p))
    except FileNotFoundError:
        raise ReferenceError(f"{p}: no such file") from None
    for k in ("mu_model", "std_model", "observation_model", "humtypes", "policies"):
        if k not in d:
            raise ReferenceError(f"{p}: field {k!r} missing")
    out = {
        "schema": SCHEMA,
        "source": (f"abps/{p.name} of cangorur/human_robot_collaboration (GPL-3.0), converted by "
                   "fabric_jax.fidelity.reference.convert_mat"),
        "type_names": [_stem(x) for x in np.asarray(d["humtypes"]).ravel()],
        "policy_names": [_stem(x) for x in np.asarray(d["policies"]).ravel()],
        "mu_model": np.asarray(d["mu_model"], np.float64).tolist(),
        "std_model": np.asarray(d["std_model"], np.float64).tolist(),
        "observation_model": np.asarray(d["observation_model"], np.float64).tolist(),
    }
    _parse(out, str(p))  # refuse what the product could not load
    if out_path is not None:
        Path(out_path).write_text(json.dumps(out, separators=(",", ":")) + "\n")
    return out


def _parse(d: dict, source: str) -> Reference:
    if d.get("schema") != SCHEMA:
        raise ReferenceError(f"{source}: field 'schema' is {d.get('schema')!r}, expected {SCHEMA!r}")
    try:
        mu = np.asarray(d["mu_model"], np.float64)
        sd = np.asarray(d["std_model"], np.float64)
        om = np.asarray(d["observation_model"], np.float64)
        tn = tuple(str(x) for x in d["type_names"])
        pn = tuple(str(x) for x in d["policy_names"])
    except KeyError as e:
        raise ReferenceError(f"{source}: field {e.args[0]!r} missing") from None
    if mu.ndim != 2 or sd.shape != mu.shape:
        raise ReferenceError(f"{source}: mu_model {mu.shape} / std_model {sd.shape} must be equal 2-D")
    n_t, n_p = mu.shape
    if om.shape != (n_p, n_t, 64):
        raise ReferenceError(f"{source}: observation_model has shape {om.shape}, expected ({n_p}, {n_t}, 64)")
    if len(tn) != n_t or len(pn) != n_p:
        raise ReferenceError(f"{source}: {len(tn)} type / {len(pn)} policy names for {n_t} x {n_p} models")
    for name, a in (("mu_model", mu), ("std_model", sd), ("observation_model", om)):
        bad = np.argwhere(~np.isfinite(a))
        if bad.size:
            raise ReferenceError(f"{source}: {name}{tuple(int(i) for i in bad[0])} is not finite")
    if np.any(om < 0):
        raise ReferenceError(f"{source}: observation_model{tuple(int(i) for i in np.argwhere(om < 0)[0])} < 0")
    sums = om.sum(-1)
    if np.any(sums <= 0):
        raise ReferenceError(f"{source}: observation_model{tuple(int(i) for i in np.argwhere(sums <= 0)[0])} "
                             "is all zero")
    off = np.argwhere(np.abs(sums - 1.0) > 1e-6)
    renorm = tuple((int(a), int(b), float(sums[a, b])) for a, b in off)
    return Reference(mu=mu, std=sd, raw_histograms=om, histograms=om / sums[..., None], type_names=tn,
                     policy_names=pn, renormalised=renorm, source=str(d.get("source", source)))


def load_reference_json(path) -> Reference:
    """A reference file in the shipped schema (e.g. one written by ``convert_mat``)."""
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise ReferenceError(f"{p}: no such file") from None
    except json.JSONDecodeError as e:
        raise ReferenceError(f"{p}: not JSON ({e})") from e
    return _parse(d, str(p))


@lru_cache(maxsize=1)
def reference_models() -> Reference:
    """The shipped targets: the original's simulation study (``data/sim_exp4_7000t.json``)."""
    f = resources.files("fabric_jax.fidelity").joinpath("data", DATA_FILE)
    return _parse(json.loads(f.read_text()), f"fabric_jax/fidelity/data/{DATA_FILE}")
