"""The online formulas of FABRIC, written once over an array namespace ``xp`` (numpy or jax.numpy).

One definition serves the offline code (``xp=jax.numpy``, under jit/vmap/scan: the
solvers' belief filter, the simulated robot, ABPS selection and type belief, the
evaluation) and the deployed runtime (``xp=numpy``, no JAX imported). This module
imports numpy only; ``jax`` is touched only when ``xp`` is jax.numpy, i.e. when the
caller has imported it already.

Every function takes ``xp`` as a keyword and keeps the dtype of its float inputs
(float32 offline, float64 in the runtime). Shapes broadcast as documented per function.

State belief (conventions of ``fabric_jax.models.pomdp``: T[a, s, s'], O[a, s', z]):

    pred(s') = sum_s b(s) T[a, s, s'];  b'(s') = pred(s') O[a, s', z] / P(z|b,a)

computed in log space, with the recoveries (``recovered=True``), never NaN:

1. unusable input belief (non-finite, no positive mass): replaced by b0 before predicting;
2. P(z|b,a) == 0 but some state can emit z under a: the prediction is smoothed,
   (1 - floor) pred + floor / S, and the update is done with it (the posterior is then
   proportional to O[a, :, z] to first order: the states that explain z);
3. no state can emit z under a: z is ignored, the posterior is the prediction.

In cases 2 and 3 ``prob_obs`` is 0.

Policy lookup: the action of argmax_k alpha_k . b over the valid vectors (ties: lowest k).

Selection scores (beta: type belief [n_types]; mu, sigma: [n_types, n_policies]; F the
performance CDF, Gaussian by default): EU = beta @ mu; U^beta = max EU;
"ei" beta @ (1 - F(U^beta)); "pi" the same at U^beta + xi (max(mu + sigma) - U^beta)^+;
"greedy" EU; "ucb" EU + c sd_beta (sd of the belief mixture); "thompson" mu[tau] for a
type tau the caller drew from beta (each side draws with its own generator).

Type belief (log space): prior = log((1 - h) beta + h / n) (the hazard), normalised;
post = prior + sum_l [log P(code_l | tau, pi_l) - max_tau log P(code_l | tau, pi_l)];
steps impossible under every type are skipped; if the posterior vanishes it restarts from
the uniform prior with the same evidence (recovery 1), else resets to uniform (recovery 2).
"""

from __future__ import annotations

import contextlib
import math
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "DEFAULT_FLOOR",
    "SCORE_METHODS",
    "INVALID_VALUE",
    "BeliefStep",
    "TypeUpdate",
    "logsumexp",
    "usable_belief",
    "predict",
    "obs_column",
    "posterior_from_prediction",
    "belief_update",
    "log_belief_update",
    "policy_values",
    "policy_lookup",
    "normal_cdf",
    "expected_utility",
    "mixture_std",
    "improvement_target",
    "selection_scores",
    "apply_hazard",
    "step_log_likelihoods",
    "type_belief_update",
]

DEFAULT_FLOOR = 1e-6
SCORE_METHODS = ("ei", "pi", "greedy", "ucb", "thompson")
_NEG = -1e30  # value of an invalid alpha-vector slot
INVALID_VALUE = _NEG  # public: the lookahead search (fabric_jax.online_search) masks with it too


class BeliefStep(NamedTuple):
    """belief: (..., S) posterior; prob_obs: (...,) P(z|b,a) (0 when a recovery fired);
    recovered: (...,) bool."""

    belief: Any
    prob_obs: Any
    recovered: Any


class TypeUpdate(NamedTuple):
    """log_belief: [n_types] normalised log posterior; log_likelihood: [n_types] sum over used
    steps of log P(code | tau, pi); n_steps / n_bad_codes / n_impossible_steps: int counts
    (used steps, masked-in out-of-alphabet steps, steps impossible under every type);
    recovery: int, 0 none, 1 restarted from uniform with the evidence, 2 reset to uniform."""

    log_belief: Any
    log_likelihood: Any
    n_steps: Any
    n_bad_codes: Any
    n_impossible_steps: Any
    recovery: Any


def _quiet(xp):
    """numpy: silence the log(0) / inf - inf warnings the guarded formulas produce on purpose."""
    if xp is np:
        return np.errstate(divide="ignore", invalid="ignore", over="ignore", under="ignore")
    return contextlib.nullcontext()


def _lse(x, xp, axis=-1, keepdims=False):
    m = x.max(axis=axis, keepdims=True)
    m = xp.where(xp.isfinite(m), m, 0.0)
    out = xp.log(xp.exp(x - m).sum(axis=axis, keepdims=True)) + m
    return out if keepdims else xp.squeeze(out, axis=axis)


def _clamp(i, n, xp):
    """Index clamped to [0, n) (traced indices cannot be checked; the callers check concrete ones)."""
    return xp.minimum(xp.maximum(xp.asarray(i), 0), n - 1)


def _broadcast(x, y, xp):
    return (x, y) if x.shape == y.shape else xp.broadcast_arrays(x, y)


def logsumexp(x, *, xp, axis=-1, keepdims=False):
    """log sum exp over ``axis``, -inf for an all -inf slice (no NaN, no warning)."""
    with _quiet(xp):
        return _lse(x, xp, axis, keepdims)


# --------------------------------------------------------------------------- state belief


def usable_belief(belief, b0, *, xp):
    """(normalised belief (..., S), replaced (...,) bool): rows without positive finite mass -> b0."""
    b = xp.where(xp.isfinite(belief), xp.maximum(belief, 0.0), 0.0)
    total = b.sum(axis=-1, keepdims=True)
    bad = ~(total > 0) | ~xp.isfinite(belief).all(axis=-1, keepdims=True)
    b = xp.where(bad, b0, b / xp.where(bad, 1.0, total))
    return b, bad[..., 0]


def predict(T, belief, action, *, xp):
    """sum_s b(s) T[a, s, :], (..., S). T (A, S, S); belief (..., S); action (...) int (clamped)."""
    Ta = T[_clamp(action, T.shape[0], xp)]  # (..., S, S)
    return xp.matmul(belief.astype(T.dtype)[..., None, :], Ta)[..., 0, :]


def obs_column(O, action, obs, *, xp):
    """O[a, :, z], (..., S). O (A, S, Z); action, obs (...) int, broadcast (clamped)."""
    a, z = _broadcast(_clamp(action, O.shape[0], xp), _clamp(obs, O.shape[2], xp), xp)
    return O[a, :, z]


def posterior_from_prediction(pred, lik, floor, *, xp):
    """Guarded posterior from a normalised prediction and a likelihood column, both (..., S).

    Returns (posterior (..., S), log P(z|b,a) (...,) (-inf when a recovery fired), recovered (...,)).
    """
    with _quiet(xp):
        return _posterior(pred, lik, floor, xp)


def _posterior(pred, lik, floor, xp):
    S = pred.shape[-1]
    log_joint = xp.log(pred) + xp.log(lik)  # -inf where either is 0; no NaN (both >= 0)
    lse = _lse(log_joint, xp, keepdims=True)
    ok = xp.isfinite(lse)
    post = xp.exp(log_joint - xp.where(ok, lse, 0.0))
    post = post / xp.maximum(post.sum(axis=-1, keepdims=True), xp.finfo(pred.dtype).tiny)
    smoothed = lik * ((1.0 - floor) * pred + floor / S)  # recovery 2
    s_tot = smoothed.sum(axis=-1, keepdims=True)
    can_emit = s_tot > 0
    rec = xp.where(can_emit, smoothed / xp.where(can_emit, s_tot, 1.0), pred)  # recovery 3
    post = xp.where(ok, post, rec)
    log_p = xp.where(ok, lse, -xp.inf)[..., 0]
    return post, log_p, ~ok[..., 0]


def belief_update(T, O, b0, belief, action, obs, *, floor=DEFAULT_FLOOR, xp) -> BeliefStep:
    """Posterior after ``action`` and observation ``obs`` with the recoveries of the module docstring.

    T (A, S, S), O (A, S, Z), b0 (S,) float; belief (..., S); action, obs (...) int.
    """
    dtype = T.dtype
    with _quiet(xp):
        b, replaced = usable_belief(belief.astype(dtype), b0.astype(dtype), xp=xp)
        pred = predict(T, b, action, xp=xp)
        pred = pred / xp.maximum(pred.sum(axis=-1, keepdims=True), xp.finfo(dtype).tiny)
        lik = obs_column(O, action, obs, xp=xp).astype(dtype)
        pred, lik = _broadcast(pred, lik, xp)
        post, log_p, rec = _posterior(pred, lik, floor, xp)
        recovered = rec | (replaced if replaced.shape == rec.shape else xp.broadcast_to(replaced, rec.shape))
        prob = xp.exp(log_p)
    return BeliefStep(belief=post, prob_obs=prob, recovered=recovered)


def log_belief_update(T, O, b0, log_belief, action, obs, *, floor=DEFAULT_FLOOR, xp):
    """The update on log beliefs (..., S): (log posterior, log P(z|b,a), recovered).

    Prediction by logsumexp over log T (entries below float range in linear space are
    propagated exactly); same recoveries; an all -inf / NaN log belief is replaced by log b0.
    """
    dtype = T.dtype
    with _quiet(xp):
        lb = log_belief.astype(dtype)
        lb = xp.where(xp.isnan(lb), -xp.inf, lb)
        norm = _lse(lb, xp, keepdims=True)
        bad = ~xp.isfinite(norm)
        lb = xp.where(bad, xp.log(b0.astype(dtype)), lb - xp.where(bad, 0.0, norm))
        log_pred = _lse(lb[..., :, None] + xp.log(T[_clamp(action, T.shape[0], xp)]), xp, axis=-2)  # (..., S)
        log_lik = xp.log(obs_column(O, action, obs, xp=xp).astype(dtype))
        log_pred, log_lik = xp.broadcast_arrays(log_pred, log_lik)
        log_joint = log_pred + log_lik
        lse = _lse(log_joint, xp, keepdims=True)
        ok = xp.isfinite(lse)
        log_post = log_joint - xp.where(ok, lse, 0.0)
        # recoveries in linear space (the prediction is normalised there; exp is safe after max-shift)
        pm = log_pred.max(axis=-1, keepdims=True)
        pred = xp.exp(log_pred - xp.where(xp.isfinite(pm), pm, 0.0))
        pred = pred / xp.maximum(pred.sum(axis=-1, keepdims=True), xp.finfo(dtype).tiny)
        rec_post, _, _ = _posterior(pred, xp.exp(log_lik), floor, xp)
        log_post = xp.where(ok, log_post, xp.log(rec_post))
    recovered = ~ok[..., 0] | xp.broadcast_to(bad[..., 0], ok.shape[:-1])
    return log_post, xp.where(ok, lse, -xp.inf)[..., 0], recovered


# --------------------------------------------------------------------------- policy lookup


def policy_values(alphas, valid, belief, *, xp):
    """alpha_k . b per vector, (..., K); invalid slots at -1e30. alphas (..., K, S); belief (..., S)."""
    v = xp.matmul(alphas, belief[..., None])[..., 0]
    return xp.where(valid, v, _NEG)


def policy_lookup(alphas, actions, valid, belief, *, xp):
    """(action (...,) int, value (...,), vector index (...,)) of the best valid vector at ``belief``."""
    vals = policy_values(alphas, valid, belief, xp=xp)
    k = xp.argmax(vals, axis=-1)
    acts = xp.broadcast_to(actions, vals.shape)  # an unbatched policy serves a batch of beliefs
    a = xp.take_along_axis(acts, k[..., None], axis=-1)[..., 0]
    v = xp.take_along_axis(vals, k[..., None], axis=-1)[..., 0]
    return a, v, k


# --------------------------------------------------------------------------- selection


def _erfc_np(x):
    return np.vectorize(math.erfc, otypes=[np.float64])(x)


def normal_cdf(x, *, xp):
    """Standard normal CDF Phi(x), elementwise: jax.scipy.special.ndtr for jax.numpy,
    0.5 erfc(-x / sqrt 2) with ``math.erfc`` (double precision, both tails) for numpy."""
    if xp is np:
        return 0.5 * _erfc_np(-np.asarray(x, np.float64) / math.sqrt(2.0))
    from jax.scipy.special import ndtr  # only reached with xp = jax.numpy: jax is imported already

    return ndtr(x)


def expected_utility(belief, mu, *, xp):
    """EU(pi) = sum_tau beta(tau) mu[tau, pi], [n_policies]."""
    return belief @ mu


def mixture_std(belief, mu, sigma, *, xp):
    """Std of U under the belief mixture of Gaussians, [n_policies]."""
    m1 = belief @ mu
    m2 = belief @ (sigma**2 + mu**2)
    return xp.sqrt(xp.maximum(m2 - m1**2, 0.0))


def improvement_target(method, belief, mu, sigma, *, pi_margin=0.25, xp):
    """The target of "ei" (U^beta = max_pi EU) or "pi" (U^beta + xi (max(mu + sigma) - U^beta)^+), scalar."""
    ub = xp.max(expected_utility(belief, mu, xp=xp))
    if method == "pi":
        ub = ub + pi_margin * xp.maximum(xp.max(mu + sigma) - ub, 0.0)
    return ub


def selection_scores(method, belief, mu, sigma, *, ucb_c=1.0, pi_margin=0.25, tau=None, cdf=None, xp):
    """Scores [n_policies] of a heuristic in ``SCORE_METHODS``; the selection is their argmax.

    belief [n_types]; mu, sigma [n_types, n_policies]; tau: the type drawn from the belief
    ("thompson" only); cdf: u -> F(u | tau, pi) [n_types, n_policies] (default: Gaussian
    ``normal_cdf((u - mu) / sigma)``; the offline code passes its ECDF here).
    """
    if method in ("ei", "pi"):
        ub = improvement_target(method, belief, mu, sigma, pi_margin=pi_margin, xp=xp)
        F = normal_cdf((ub - mu) / sigma, xp=xp) if cdf is None else cdf(ub)
        return belief @ (1.0 - F)
    if method == "greedy":
        return expected_utility(belief, mu, xp=xp)
    if method == "ucb":
        return expected_utility(belief, mu, xp=xp) + ucb_c * mixture_std(belief, mu, sigma, xp=xp)
    if method == "thompson":
        if tau is None:
            raise ValueError("selection_scores('thompson'): pass tau, the type drawn from the belief")
        return mu[tau]
    raise ValueError(f"unknown selection method {method!r}; choose one of {SCORE_METHODS}")


# --------------------------------------------------------------------------- type belief


def apply_hazard(log_belief, hazard, *, xp):
    """log((1 - h) beta + h / n) over the last axis; h in [0, 1]; h = 0 returns beta unchanged."""
    with _quiet(xp):
        return _hazard(log_belief, hazard, xp)


def _hazard(log_belief, hazard, xp):
    h = xp.asarray(hazard, dtype=log_belief.dtype)
    mixed = xp.logaddexp(xp.log1p(-h) + log_belief, xp.log(h) - math.log(log_belief.shape[-1]))
    return xp.where(h > 0, mixed, log_belief)


def step_log_likelihoods(log_probs, policy, codes, mask, *, xp):
    """Per-step log P(code_l | tau, pi_l) [L, n_types] (0 on unused rows), used [L], bad [L].

    log_probs [n_policies, n_types, n_codes]; policy int or [L]; codes [L] int; mask [L] bool.
    Out-of-alphabet codes / policies are not used (``bad`` where masked in).
    """
    n_p, _, n_c = log_probs.shape
    pol = xp.broadcast_to(policy, codes.shape)
    in_range = (codes >= 0) & (codes < n_c) & (pol >= 0) & (pol < n_p)
    lp = log_probs[_clamp(pol, n_p, xp), :, _clamp(codes, n_c, xp)]  # [L, n_types]
    use = mask & in_range
    return xp.where(use[:, None], lp, 0.0), use, mask & ~in_range


def type_belief_update(log_probs, log_belief, policy, codes, mask, hazard, *, xp) -> TypeUpdate:
    """Bayes update of the type belief from one task's (or segment's) codes, with the hazard
    and the recoveries of the module docstring. log_belief [n_types] (need not be normalised)."""
    n_t = log_probs.shape[-2]
    lp, use, bad = step_log_likelihoods(log_probs, policy, codes, mask, xp=xp)
    with _quiet(xp):
        step_max = lp.max(axis=-1)  # [L]
        impossible = use & ~xp.isfinite(step_max)
        use = use & ~impossible
        centred = xp.where(use[:, None], lp - xp.where(use, step_max, 0.0)[:, None], 0.0)
        ll_c = centred.sum(axis=0)  # [n_types] <= 0; -inf where a used step is impossible for that type
        loglik = ll_c + xp.sum(xp.where(use, step_max, 0.0))

        prior = _hazard(log_belief, hazard, xp)
        prior = prior - _lse(prior, xp)
        post = prior + ll_c
        lse = _lse(post, xp)
        ok = xp.isfinite(lse) & ~xp.any(xp.isnan(post))

        uni = xp.full((n_t,), -math.log(n_t), dtype=log_belief.dtype)
        post1 = uni + ll_c
        lse1 = _lse(post1, xp)
        ok1 = xp.isfinite(lse1)

        out = xp.where(ok, post - lse, xp.where(ok1, post1 - lse1, uni))
    recovery = xp.where(ok, 0, xp.where(ok1, 1, 2))
    return TypeUpdate(log_belief=out, log_likelihood=loglik, n_steps=xp.sum(use), n_bad_codes=xp.sum(bad),
                      n_impossible_steps=xp.sum(impossible), recovery=recovery)
