"""Unsupervised fitting of T and O from observation sequences given the actions (states hidden).

The log-likelihood of a sequence is the forward algorithm in log space,
log p(z_1..z_L | a_1..a_L, b0). The parameters are logits of T and O masked to
the base model's zero structure (forbidden entries stay exactly zero); the fit
maximises the mean per-step log-likelihood with optax (Adam by default). Baum–Welch
(EM with the forward–backward recursions in log space) is the alternative.
Everything is batched over sequences and jitted.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from fabric_jax.learning.sequences import Sequences
from fabric_jax.models.pomdp import POMDP, check

__all__ = ["sequence_loglik", "fit_gradient", "fit_em", "expected_counts", "UnsupervisedFit"]

_NEG = -1e30


@dataclasses.dataclass(frozen=True)
class UnsupervisedFit:
    model: POMDP
    loglik: Any  # (n_iter,) mean per-step log-likelihood during the fit
    iterations: int


def _log(x):
    return jnp.where(x > 0, jnp.log(jnp.where(x > 0, x, 1.0)), _NEG)


def _forward(logT, logO, logb0, actions, obs, mask):
    """Per-sequence log-likelihood and the forward messages. actions/obs/mask: (L,)."""

    def step(log_alpha, x):
        a, z, m = x
        pred = jax.nn.logsumexp(log_alpha[:, None] + logT[a], axis=0)
        new = pred + logO[a, :, z]
        c = jax.nn.logsumexp(new)
        new = new - c
        return jnp.where(m, new, log_alpha), (jnp.where(m, c, 0.0), log_alpha)

    _, (cs, alphas) = jax.lax.scan(step, logb0, (actions, obs, mask))
    return cs.sum(), alphas


def sequence_loglik(model: POMDP, seqs: Sequences):
    """log p(obs | actions) per sequence, (N,). Never NaN: impossible data gives about -1e30."""
    m = model.as_jax()
    logT, logO, logb0 = _log(m.T), _log(m.O), _log(m.b0)
    f = jax.vmap(lambda a, z, k: _forward(logT, logO, logb0, a, z, k)[0])
    return jax.jit(f)(jnp.asarray(seqs.actions), jnp.asarray(seqs.obs), jnp.asarray(seqs.mask))


def _masked_log_softmax(logits, support):
    logits = jnp.where(support, logits, _NEG)
    return jnp.where(support, jax.nn.log_softmax(logits, axis=-1), _NEG)


def fit_gradient(base: POMDP, seqs: Sequences, *, steps: int = 300, learning_rate: float = 0.05,
                 optimizer: optax.GradientTransformation | None = None, fit_T: bool = True,
                 fit_O: bool = True) -> UnsupervisedFit:
    """Maximum likelihood by gradient ascent on masked logits, starting from ``base``."""
    base = check(base)
    m = base.as_jax()
    supT, supO = m.T > 0, m.O > 0
    params = {"T": _log(m.T), "O": _log(m.O)}
    opt = optimizer or optax.adam(learning_rate)
    state = opt.init(params)
    logb0 = _log(m.b0)
    A, Z, M = jnp.asarray(seqs.actions), jnp.asarray(seqs.obs), jnp.asarray(seqs.mask)
    n_steps = jnp.maximum(M.sum(), 1)

    def loss(p):
        logT = _masked_log_softmax(p["T"], supT) if fit_T else _log(m.T)
        logO = _masked_log_softmax(p["O"], supO) if fit_O else _log(m.O)
        ll = jax.vmap(lambda a, z, k: _forward(logT, logO, logb0, a, z, k)[0])(A, Z, M)
        return -ll.sum() / n_steps

    @jax.jit
    def run(params, state):
        def body(carry, _):
            p, s = carry
            val, g = jax.value_and_grad(loss)(p)
            g = jax.tree_util.tree_map(lambda x: jnp.nan_to_num(x), g)
            upd, s = opt.update(g, s, p)
            return (optax.apply_updates(p, upd), s), -val

        (p, s), hist = jax.lax.scan(body, (params, state), None, length=steps)
        return p, hist

    p, hist = run(params, state)
    T = np.asarray(jax.nn.softmax(jnp.where(supT, p["T"], _NEG), -1) * supT, np.float64) if fit_T else np.asarray(base.T)
    O = np.asarray(jax.nn.softmax(jnp.where(supO, p["O"], _NEG), -1) * supO, np.float64) if fit_O else np.asarray(base.O)
    T, O = T / T.sum(-1, keepdims=True), O / O.sum(-1, keepdims=True)
    model = check(base.as_numpy().replace(T=T, O=O, name=(base.name or "model") + "+ml"))
    return UnsupervisedFit(model=model, loglik=np.asarray(hist), iterations=steps)


def _backward(logT, logO, actions, obs, mask, S):
    def step(log_beta, x):
        a, z, m = x
        new = jax.nn.logsumexp(logT[a] + (logO[a, :, z] + log_beta)[None, :], axis=1)
        new = new - jax.nn.logsumexp(new)
        return jnp.where(m, new, log_beta), log_beta

    _, betas = jax.lax.scan(step, jnp.zeros(S), (actions, obs, mask), reverse=True)
    return betas  # betas[t] = message after step t (for the state reached at step t)


def _estep(T, O, *, logb0, A, Z, M):
    """Expected transition counts (A, S, S), emission counts (A, S, Z) and the total log-likelihood."""
    Aa, S, Zn = O.shape
    logT, logO = _log(T), _log(O)

    def one(a, z, k):
        ll, alphas = _forward(logT, logO, logb0, a, z, k)
        betas = _backward(logT, logO, a, z, k, S)
        # xi_t(s, s') ∝ alpha_t(s) T[a_t, s, s'] O[a_t, s', z_t] beta_t(s')
        lx = alphas[:, :, None] + logT[a] + (logO[a, :, z] + betas)[:, None, :]
        lx = lx - jax.nn.logsumexp(lx, axis=(1, 2), keepdims=True)
        xi = jnp.exp(lx) * k[:, None, None]
        gamma_next = xi.sum(1)  # (L, S') posterior of the state after step t
        cT = jnp.zeros((Aa, S, S)).at[a].add(xi)
        cO = jnp.zeros((Aa, S, Zn)).at[a, :, z].add(gamma_next)
        return cT, cO, ll

    cT, cO, ll = jax.vmap(one)(A, Z, M)
    return cT.sum(0), cO.sum(0), ll.sum()


def expected_counts(model: POMDP, seqs: Sequences):
    """Posterior expected counts under ``model``: (C_T (A, S, S), C_O (A, S, Z)) over the unmasked steps.

    Their row sums are the data each row of T and O effectively rests on (for unsupervised fits).
    """
    m = model.as_jax()
    cT, cO, _ = jax.jit(_estep)(m.T, m.O, logb0=_log(m.b0), A=jnp.asarray(seqs.actions), Z=jnp.asarray(seqs.obs),
                                M=jnp.asarray(seqs.mask))
    return np.asarray(cT, np.float64), np.asarray(cO, np.float64)


def fit_em(base: POMDP, seqs: Sequences, *, iterations: int = 50, prior: float = 1e-3) -> UnsupervisedFit:
    """Baum–Welch: expected transition and emission counts, rows renormalised on the base support.

    ``prior`` adds that many pseudo-counts (times the base row) so unseen rows stay at the base.
    """
    base = check(base)
    m = base.as_jax()
    supT, supO = m.T > 0, m.O > 0
    logb0 = _log(m.b0)
    A, Z, M = jnp.asarray(seqs.actions), jnp.asarray(seqs.obs), jnp.asarray(seqs.mask)

    estep = functools.partial(_estep, logb0=logb0, A=A, Z=Z, M=M)

    @jax.jit
    def run(T, O):
        def body(carry, _):
            T, O = carry
            cT, cO, ll = estep(T, O)
            cT = jnp.where(supT, cT + prior * m.T, 0.0)
            cO = jnp.where(supO, cO + prior * m.O, 0.0)
            T = cT / jnp.maximum(cT.sum(-1, keepdims=True), 1e-30)
            O = cO / jnp.maximum(cO.sum(-1, keepdims=True), 1e-30)
            return (T, O), ll

        return jax.lax.scan(body, (T, O), None, length=iterations)

    (T, O), hist = run(m.T, m.O)
    n_steps = max(int(np.asarray(seqs.mask).sum()), 1)
    T, O = np.asarray(T, np.float64), np.asarray(O, np.float64)
    T, O = T / T.sum(-1, keepdims=True), O / O.sum(-1, keepdims=True)
    model = check(base.as_numpy().replace(T=T, O=O, name=(base.name or "model") + "+em"))
    return UnsupervisedFit(model=model, loglik=np.asarray(hist) / n_steps, iterations=iterations)
