"""Observation model P(sigma | tau, pi) of ABPS, model validation, and the loader for the original's models.

The per-step observation sigma is the boolean observable vector packed into an
integer code, bit i = observable i (``encode_observables``). The original uses 6
bits (human detected, looking around, grasped successfully, grasp failed,
warning, idle: 64 codes); the 9-bit code adds task success, task fail, subtask
success / fail ... as the sensing module orders them (512 codes). The model is a
per-(policy, type) histogram of codes with additive (Laplace) smoothing, stored
as log probabilities ``log_probs[n_policies, n_types, n_codes]``.

Codes outside ``[0, n_codes)`` are refused on the host (``validate_codes``) with
the offending (policy, type, step) and value. Inside jit, where nothing can be
raised, the belief update masks such steps out and counts them (see
``type_belief.type_belief_update``).
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import struct
from fabric_jax.abps.performance import PerformanceModel, gaussian_model, is_traced

__all__ = [
    "ObservationModel",
    "fit_observation_model",
    "encode_observables",
    "validate_codes",
    "check_models",
    "load_original_models",
    "OriginalModels",
]


@struct.dataclass
class ObservationModel:
    """log P(code | tau, pi): log_probs[n_policies, n_types, n_codes] (natural log, rows logsumexp to 0)."""

    log_probs: Any  # [n_policies, n_types, n_codes]

    @property
    def n_policies(self) -> int:
        return int(self.log_probs.shape[-3])

    @property
    def n_types(self) -> int:
        return int(self.log_probs.shape[-2])

    @property
    def n_codes(self) -> int:
        return int(self.log_probs.shape[-1])

    @property
    def probs(self):
        return jnp.exp(self.log_probs)


def encode_observables(bits):
    """Pack boolean observables [..., n_bits] into integer codes [...] (bit i = observable i)."""
    b = jnp.asarray(bits).astype(jnp.int32)
    w = (2 ** jnp.arange(b.shape[-1], dtype=jnp.int32))
    return (b * w).sum(-1).astype(jnp.int32)


def _is_traced(*xs) -> bool:
    return is_traced(*xs)


def validate_codes(codes, n_codes: int, mask=None, what: str = "codes") -> None:
    """Raise ValueError if a (masked-in) code is outside [0, n_codes). Host-side; codes concrete."""
    c = np.asarray(codes)
    if not np.issubdtype(c.dtype, np.integer):
        if not np.all(np.isfinite(c)) or not np.all(c == np.round(c)):
            raise ValueError(f"{what}: observation codes must be integers, got dtype {c.dtype}")
    m = np.ones(c.shape, bool) if mask is None else np.broadcast_to(np.asarray(mask, bool), c.shape)
    bad = np.argwhere(((c < 0) | (c >= n_codes)) & m)
    if bad.size:
        idx = tuple(int(i) for i in bad[0])
        raise ValueError(
            f"{what}[{', '.join(map(str, idx))}] = {int(c[idx])} is outside the model's "
            f"observation alphabet [0, {n_codes}) ({len(bad)} such steps)"
        )


def fit_observation_model(codes, mask=None, n_codes: int = 64, smoothing: float = 1.0) -> ObservationModel:
    """Histogram of per-step codes per (policy, type), additively smoothed.

    codes: [n_policies, n_types, n_steps] int (all steps of all tasks of a pair,
    flattened); mask: same shape bool (True = a real step), default all True.
    n_codes: 64 (6-bit code) or 512 (9-bit), any positive int accepted.
    smoothing: pseudo-count added to every code (> 0 keeps every log prob finite).
    P(c | tau, pi) = (count(c) + smoothing) / (n_steps + smoothing * n_codes).
    """
    if n_codes <= 0:
        raise ValueError(f"fit_observation_model: n_codes must be positive, got {n_codes}")
    if smoothing < 0:
        raise ValueError(f"fit_observation_model: smoothing must be >= 0, got {smoothing}")
    c = jnp.asarray(codes)
    if c.ndim != 3:
        raise ValueError(
            f"fit_observation_model: codes must be [n_policies, n_types, n_steps], got shape {c.shape}"
        )
    m = jnp.ones(c.shape, bool) if mask is None else jnp.asarray(mask, bool)
    if m.shape != c.shape:
        raise ValueError(f"fit_observation_model: mask shape {m.shape} != codes shape {c.shape}")
    if not _is_traced(c, m):
        validate_codes(c, n_codes, m, what="fit_observation_model: codes")
        if smoothing == 0:
            empty = np.argwhere(np.asarray(m).sum(-1) == 0)
            if empty.size:
                p, t = empty[0]
                raise ValueError(
                    f"fit_observation_model: no step for (policy={p}, type={t}) and smoothing=0"
                )
    return _fit_obs(c.astype(jnp.int32), m, n_codes, float(smoothing))


def _fit_obs(c, m, n_codes, smoothing):
    # scatter-add into [n_policies * n_types * n_codes]: memory O(steps), not O(steps * n_codes)
    n_p, n_t, _ = c.shape
    pair = (jnp.arange(n_p)[:, None, None] * n_t + jnp.arange(n_t)[None, :, None]) * n_codes
    idx = (pair + jnp.clip(c, 0, n_codes - 1)).ravel()
    counts = jnp.zeros(n_p * n_t * n_codes, jnp.float32).at[idx].add(m.ravel().astype(jnp.float32))
    counts = counts.reshape(n_p, n_t, n_codes) + smoothing
    logp = jnp.log(counts) - jnp.log(counts.sum(-1, keepdims=True))
    return ObservationModel(log_probs=logp)


_fit_obs = jax.jit(_fit_obs, static_argnums=(2, 3))


def check_models(perf_model: PerformanceModel, obs_model: ObservationModel | None = None,
                 library=None, atol: float = 1e-4) -> None:
    """Refuse inconsistent ABPS models with a ValueError naming the field, index and value.

    Checks: shapes 2-D / 3-D; n_types and n_policies agree between the models (and
    with ``library``, a stacked ``Policy`` with a leading policy axis, if given);
    mu finite; sigma finite and > 0; ECDF samples/counts consistent; log_probs
    not NaN, no +inf, every row normalised (logsumexp within ``atol`` of 0) and
    no row impossible everywhere; the library's bounds finite.
    """
    problems: list[str] = []
    mu = np.asarray(perf_model.mu)
    sg = np.asarray(perf_model.sigma)
    if mu.ndim != 2:
        raise ValueError(f"perf_model.mu must be [n_types, n_policies], got shape {mu.shape}")
    if sg.shape != mu.shape:
        raise ValueError(f"perf_model.sigma shape {sg.shape} != perf_model.mu shape {mu.shape}")
    n_t, n_p = mu.shape

    def first_bad(arr, cond, field, names, why):
        bad = np.argwhere(cond)
        if bad.size:
            idx = tuple(int(i) for i in bad[0])
            loc = ", ".join(f"{n}={i}" for n, i in zip(names, idx))
            problems.append(f"{field}[{loc}] = {arr[idx].item()}: {why} ({len(bad)} such entries)")

    first_bad(mu, ~np.isfinite(mu), "perf_model.mu", ("type", "policy"), "not finite")
    first_bad(sg, ~np.isfinite(sg) | ~(sg > 0), "perf_model.sigma", ("type", "policy"), "must be finite and > 0")
    if perf_model.kind == "ecdf":
        if perf_model.samples is None or perf_model.counts is None:
            problems.append("perf_model: kind='ecdf' needs samples and counts")
        else:
            s = np.asarray(perf_model.samples)
            if s.shape[:2] != (n_t, n_p):
                problems.append(f"perf_model.samples shape {s.shape} does not start with {(n_t, n_p)}")
            first_bad(s, np.isnan(s), "perf_model.samples", ("type", "policy", "k"), "NaN")
            cnt = np.asarray(perf_model.counts)
            first_bad(cnt, cnt < 1, "perf_model.counts", ("type", "policy"), "no sample")
    elif perf_model.kind != "gaussian":
        problems.append(f"perf_model.kind must be 'gaussian' or 'ecdf', got {perf_model.kind!r}")

    if obs_model is not None:
        lp = np.asarray(obs_model.log_probs, np.float64)
        if lp.ndim != 3:
            raise ValueError(
                f"obs_model.log_probs must be [n_policies, n_types, n_codes], got shape {lp.shape}"
            )
        if lp.shape[:2] != (n_p, n_t):
            problems.append(
                f"mismatched models: obs_model has {lp.shape[0]} policies x {lp.shape[1]} types, "
                f"perf_model has {n_p} policies x {n_t} types"
            )
        first_bad(lp, np.isnan(lp), "obs_model.log_probs", ("policy", "type", "code"), "NaN")
        first_bad(lp, lp == np.inf, "obs_model.log_probs", ("policy", "type", "code"), "+inf")
        with np.errstate(all="ignore"):
            mx = lp.max(-1, keepdims=True)
            lse = (np.log(np.exp(lp - mx).sum(-1)) + mx[..., 0])
        bad = ~np.isnan(lse) & ~(np.abs(np.where(np.isfinite(lse), lse, np.inf)) <= atol)
        if np.any(bad):
            p, t = (int(i) for i in np.argwhere(bad)[0])
            problems.append(
                f"obs_model.log_probs[policy={p}, type={t}] sums to {np.exp(lse[p, t]):.6g}, "
                f"not 1 (within {atol}); {int(bad.sum())} such rows"
            )

    if library is not None:
        for field in ("lower", "upper"):
            v = np.asarray(getattr(library, field))
            if v.ndim == 0 or v.shape[0] != n_p:
                problems.append(
                    f"library.{field} has shape {v.shape}, expected a leading policy axis of {n_p}"
                )
            first_bad(v, np.isnan(v), f"library.{field}", ("policy", "i", "j"), "NaN bound")
    if problems:
        raise ValueError("invalid ABPS models:\n  - " + "\n  - ".join(problems))


@dataclasses.dataclass(frozen=True)
class OriginalModels:
    """The original's trained models, converted. type_names / policy_names in model order."""

    perf: PerformanceModel
    obs: ObservationModel
    type_names: tuple[str, ...]
    policy_names: tuple[str, ...]
    n_observables: int
    raw_observation_model: np.ndarray  # [n_policies, n_types, n_codes] float64, as in the file
    renormalised_rows: tuple[tuple[int, int, float], ...]  # (policy, type, original sum)


def load_original_models(path, normalise: bool = True, sigma_floor: float = 1e-3,
                         row_atol: float = 1e-6) -> OriginalModels:
    """Read an original ABPS ``.mat`` (mu_model, std_model [types x policies],
    observation_model [policies x types x 2^n_obs], humtypes, policies).

    Rows of observation_model that do not sum to 1 (within row_atol) are
    renormalised with a warning naming them when ``normalise`` (default), else
    refused. Zero probabilities become -inf log probs. std_model is used as
    sigma (floored at sigma_floor). The original's EI added 2 to sigma and its
    belief update added 1e-4 to each probability; neither is reproduced here.
    """
    import scipy.io

    p = Path(path)
    try:
        d = scipy.io.loadmat(str(p))
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: no such file")
    except Exception as e:  # scipy raises several types for a bad file
        raise ValueError(f"{p}: not a readable MATLAB .mat file ({e})") from e
    for k in ("mu_model", "std_model", "observation_model"):
        if k not in d:
            raise ValueError(f"{p}: field {k!r} missing (have {sorted(x for x in d if not x.startswith('__'))})")
    mu = np.asarray(d["mu_model"], np.float64)
    sd = np.asarray(d["std_model"], np.float64)
    om = np.asarray(d["observation_model"], np.float64)
    if mu.ndim != 2 or sd.shape != mu.shape:
        raise ValueError(f"{p}: mu_model {mu.shape} and std_model {sd.shape} must be equal [types x policies]")
    n_t, n_p = mu.shape
    if om.ndim != 3 or om.shape[:2] != (n_p, n_t):
        raise ValueError(
            f"{p}: observation_model shape {om.shape} does not match mu_model {mu.shape}: "
            f"expected [{n_p} policies, {n_t} types, n_codes]"
        )
    for name, arr in (("mu_model", mu), ("std_model", sd), ("observation_model", om)):
        bad = np.argwhere(~np.isfinite(arr))
        if bad.size:
            raise ValueError(f"{p}: {name}{tuple(int(i) for i in bad[0])} is not finite")
    bad = np.argwhere(om < 0)
    if bad.size:
        raise ValueError(f"{p}: observation_model{tuple(int(i) for i in bad[0])} is negative")
    if np.any(sd < 0):
        i = tuple(int(x) for x in np.argwhere(sd < 0)[0])
        raise ValueError(f"{p}: std_model{i} = {sd[i]} is negative")

    def names(key, n):
        if key not in d:
            return tuple(f"{key}{i}" for i in range(n))
        v = np.asarray(d[key]).ravel()
        out = tuple(str(x).strip() for x in v)
        if len(out) != n:
            raise ValueError(f"{p}: {key} has {len(out)} entries, the models have {n}")
        return out

    type_names = names("humtypes", n_t)
    policy_names = names("policies", n_p)
    n_obs = int(np.asarray(d.get("num_of_observables", [[int(np.log2(om.shape[2]))]])).ravel()[0])
    if 2**n_obs != om.shape[2]:
        raise ValueError(f"{p}: num_of_observables={n_obs} but observation_model has {om.shape[2]} codes")
    sums = om.sum(-1)
    off = np.argwhere(np.abs(sums - 1.0) > row_atol)
    renorm = tuple((int(a), int(b), float(sums[a, b])) for a, b in off)
    if renorm:
        listing = ", ".join(f"({policy_names[a]}, {type_names[b]}) sums to {s:.4f}" for a, b, s in renorm[:6])
        more = "" if len(renorm) <= 6 else f" and {len(renorm) - 6} more"
        if not normalise:
            raise ValueError(f"{p}: observation_model rows do not sum to 1: {listing}{more}")
        if np.any(sums <= 0):
            a, b = (int(i) for i in np.argwhere(sums <= 0)[0])
            raise ValueError(f"{p}: observation_model[{a}, {b}] is all zero")
        warnings.warn(f"{p}: renormalised observation_model rows: {listing}{more}", stacklevel=2)
        om_n = om / sums[..., None]
    else:
        om_n = om
    with np.errstate(divide="ignore"):
        logp = np.log(om_n)
    perf = gaussian_model(mu, sd, sigma_floor=sigma_floor)
    obs = ObservationModel(log_probs=jnp.asarray(logp, jnp.float32))
    return OriginalModels(perf, obs, type_names, policy_names, n_obs, om, renorm)
