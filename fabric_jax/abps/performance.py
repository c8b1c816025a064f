"""Performance model P(U | tau, pi) of ABPS: the distribution of one task's discounted utility.

Axis order follows the original's ``mu_model`` / ``std_model``: ``[n_types, n_policies]``.
Rollout utilities come in as ``[n_policies, n_types, n_tasks]`` (the order the
rollouts are produced in) and are transposed on fitting.

Two kinds (static metadata, so one compile serves one kind):

- ``"gaussian"`` (the original): U | tau, pi ~ N(mu, sigma^2), sigma floored at
  ``sigma_floor`` > 0 so the CDF is defined even for deterministic pairs.
- ``"ecdf"``: the empirical CDF of the recorded utilities, kept sorted in
  ``samples[n_types, n_policies, n_max]``; unused slots (masked tasks) are +inf
  and ``counts`` says how many are real. mu / sigma are still stored (sample
  mean / floored sample std) for greedy, UCB and regret.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import online, struct

__all__ = [
    "PerformanceModel",
    "fit_performance",
    "gaussian_model",
    "cdf",
    "cdf_table",
    "expected_utility",
    "mixture_std",
    "DEFAULT_SIGMA_FLOOR",
]

DEFAULT_SIGMA_FLOOR = 1e-3
KINDS = ("gaussian", "ecdf")

try:  # public in jax 0.4.30 .. 0.10; fall back in case a later release moves it
    _Tracer = jax.core.Tracer
except AttributeError:  # pragma: no cover
    from jax._src.core import Tracer as _Tracer


def is_traced(*xs) -> bool:
    """True if any argument is a JAX tracer (inside jit/vmap/scan), where host checks cannot run."""
    return any(isinstance(x, _Tracer) for x in xs)


@struct.dataclass
class PerformanceModel:
    """P(U | tau, pi). mu, sigma: [n_types, n_policies] (utility units; sigma > 0).

    samples: [n_types, n_policies, n_max] sorted utilities, +inf padded (``kind="ecdf"``),
    or None; counts: [n_types, n_policies] int32 number of real samples, or None.
    kind: "gaussian" | "ecdf" (static).
    """

    mu: Any  # [n_types, n_policies] mean utility
    sigma: Any  # [n_types, n_policies] standard deviation (> 0)
    samples: Any = None  # [n_types, n_policies, n_max] sorted, +inf padded ("ecdf"), or None
    counts: Any = None  # [n_types, n_policies] int32 real samples, or None
    kind: str = struct.static_field(default="gaussian")  # "gaussian" | "ecdf"

    @property
    def n_types(self) -> int:
        return int(self.mu.shape[-2])

    @property
    def n_policies(self) -> int:
        return int(self.mu.shape[-1])



def gaussian_model(mu, sigma, sigma_floor: float = DEFAULT_SIGMA_FLOOR) -> PerformanceModel:
    """A Gaussian model from tables mu, sigma [n_types, n_policies]; sigma floored at sigma_floor."""
    mu = jnp.asarray(mu, jnp.float32)
    sigma = jnp.maximum(jnp.asarray(sigma, jnp.float32), sigma_floor)
    return PerformanceModel(mu=mu, sigma=sigma, kind="gaussian")


def fit_performance(
    utilities,
    kind: str = "gaussian",
    mask=None,
    sigma_floor: float = DEFAULT_SIGMA_FLOOR,
    ddof: int = 1,
) -> PerformanceModel:
    """Fit P(U | tau, pi) from rollouts.

    utilities: [n_policies, n_types, n_tasks] discounted task utilities;
    mask: same shape, bool (True = a real task), default all True.
    kind: "gaussian" (mean, floored std) or "ecdf" (sorted samples, plus mean / std).
    ddof: 1 (default) is MATLAB's ``std`` as the original used, N - 1 in the
    denominator (a pair with one task gets the floor); 0 for the population std.
    Refuses NaN/inf utilities among the masked-in tasks and (policy, type) pairs
    with no task. Jittable given a static ``kind`` when inputs are traced
    (the checks then run only on concrete inputs).
    """
    if kind not in KINDS:
        raise ValueError(f"fit_performance: kind must be one of {KINDS}, got {kind!r}")
    u = jnp.asarray(utilities, jnp.float32)
    if u.ndim != 3:
        raise ValueError(
            f"fit_performance: utilities must be [n_policies, n_types, n_tasks], got shape {u.shape}"
        )
    m = jnp.ones(u.shape, bool) if mask is None else jnp.asarray(mask, bool)
    if m.shape != u.shape:
        raise ValueError(f"fit_performance: mask shape {m.shape} != utilities shape {u.shape}")
    if not is_traced(u, m):
        un, mn = np.asarray(u), np.asarray(m)
        bad = np.argwhere(~np.isfinite(un) & mn)
        if bad.size:
            p, t, k = bad[0]
            raise ValueError(
                f"fit_performance: utilities[policy={p}, type={t}, task={k}] = {un[p, t, k]} "
                f"is not finite ({len(bad)} such entries)"
            )
        empty = np.argwhere(mn.sum(-1) == 0)
        if empty.size:
            p, t = empty[0]
            raise ValueError(
                f"fit_performance: no task recorded for (policy={p}, type={t}) ({len(empty)} such pairs)"
            )
    # to [n_types, n_policies, n_tasks]
    u = jnp.swapaxes(u, 0, 1)
    m = jnp.swapaxes(m, 0, 1)
    n = jnp.maximum(m.sum(-1), 1)
    uz = jnp.where(m, u, 0.0)
    mu = uz.sum(-1) / n
    var = jnp.where(m, (u - mu[..., None]) ** 2, 0.0).sum(-1) / jnp.maximum(n - ddof, 1)
    sigma = jnp.maximum(jnp.sqrt(var), sigma_floor)
    if kind == "gaussian":
        return PerformanceModel(mu=mu, sigma=sigma, kind="gaussian")
    samples = jnp.sort(jnp.where(m, u, jnp.inf), axis=-1)
    return PerformanceModel(
        mu=mu, sigma=sigma, samples=samples, counts=m.sum(-1).astype(jnp.int32), kind="ecdf"
    )


def cdf_table(pm: PerformanceModel, u):
    """F(u | tau, pi) for every pair, [n_types, n_policies]. u: scalar or broadcastable to that."""
    u = jnp.asarray(u, jnp.float32)
    if pm.kind == "gaussian":
        return online.normal_cdf((u - pm.mu) / pm.sigma, xp=jnp)
    # ECDF: fraction of real samples <= u (padding is +inf, never <= a finite u).
    ub = jnp.broadcast_to(u, pm.mu.shape)[..., None]
    le = (pm.samples <= ub).sum(-1)
    return le / jnp.maximum(pm.counts, 1)


def cdf(pm: PerformanceModel, u, type_, policy):
    """F(u | tau=type_, pi=policy): P(U <= u). Scalars or broadcastable index arrays."""
    u = jnp.asarray(u, jnp.float32)
    if pm.kind == "gaussian":
        return online.normal_cdf((u - pm.mu[type_, policy]) / pm.sigma[type_, policy], xp=jnp)
    s = pm.samples[type_, policy]
    le = (s <= jnp.asarray(u)[..., None]).sum(-1)
    return le / jnp.maximum(pm.counts[type_, policy], 1)


def expected_utility(pm: PerformanceModel, belief):
    """Sum_tau beta(tau) E[U | tau, pi], [n_policies]. belief: [n_types] probabilities."""
    return online.expected_utility(jnp.asarray(belief, jnp.float32), pm.mu, xp=jnp)


def mixture_std(pm: PerformanceModel, belief):
    """Std of U under the belief mixture sum_tau beta(tau) P(U | tau, pi), [n_policies]."""
    return online.mixture_std(jnp.asarray(belief, jnp.float32), pm.mu, pm.sigma, xp=jnp)
