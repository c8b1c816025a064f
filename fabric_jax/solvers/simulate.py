"""Monte-Carlo episodes of an alpha-vector policy in its own POMDP: the empirical discounted return.

Each episode draws s_0 ~ b0, then for t < horizon: a_t = policy_action(policy, b_t),
s_{t+1} ~ T[a_t, s_t], z_t ~ O[a_t, s_{t+1}], reward R[a_t, s_t, s_{t+1}] discounted by
gamma^t, and b_{t+1} = belief_update(model, b_t, a_t, z_t). Episodes are a ``lax.scan``
over time vmapped over episodes, jitted once per (n_episodes, horizon, shapes).

The return is truncated at ``horizon``: the omitted tail is at most
``gamma^horizon * max|R| / (1 - gamma)`` (``truncation_bound``).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax.models.pomdp import POMDP, check
from fabric_jax.solvers.belief import belief_update
from fabric_jax.solvers.policy import Policy, policy_action

__all__ = ["SimResult", "simulate", "simulate_batch", "truncation_bound"]


class SimResult(NamedTuple):
    """mean_return (...,): mean discounted return; std_err (...,): its standard error;
    returns (..., n_episodes): per-episode discounted returns."""

    mean_return: Any
    std_err: Any
    returns: Any


def truncation_bound(model: POMDP, horizon: int) -> float:
    """Largest possible |discounted return after step ``horizon``| (float, for gamma < 1)."""
    g = float(np.asarray(model.gamma))
    rmax = float(np.max(np.abs(np.asarray(model.R))))
    return float("inf") if g >= 1.0 else g**horizon * rmax / (1.0 - g)


def _episode(model: POMDP, policy: Policy, key, horizon: int):
    dt = jnp.result_type(float)
    T, O, R = (jnp.asarray(x, dt) for x in (model.T, model.O, model.R))
    gamma, b0 = jnp.asarray(model.gamma, dt), jnp.asarray(model.b0, dt)
    k0, key = jax.random.split(key)
    s0 = jax.random.categorical(k0, jnp.log(b0))

    def step(c, k):
        s, b, disc, ret = c
        ks, kz = jax.random.split(k)
        a = policy_action(policy, b)
        s2 = jax.random.categorical(ks, jnp.log(T[a, s]))
        z = jax.random.categorical(kz, jnp.log(O[a, s2]))
        ret = ret + disc * R[a, s, s2]
        b2 = belief_update(model, b, a, z).belief
        return (s2, b2, disc * gamma, ret), None

    c0 = (s0, b0, jnp.asarray(1.0, dt), jnp.asarray(0.0, dt))
    (_, _, _, ret), _ = jax.lax.scan(step, c0, jax.random.split(key, horizon))
    return ret


def _sim_core(key, model, policy, n_episodes: int, horizon: int):
    rets = jax.vmap(lambda k: _episode(model, policy, k, horizon))(jax.random.split(key, n_episodes))
    mean = jnp.mean(rets)
    se = jnp.std(rets, ddof=1) / jnp.sqrt(n_episodes) if n_episodes > 1 else jnp.asarray(jnp.inf, rets.dtype)
    return SimResult(mean, se, rets)


@functools.partial(jax.jit, static_argnames=("n_episodes", "horizon"))
def _sim_jit(key, model, policy, n_episodes, horizon):
    return _sim_core(key, model, policy, n_episodes, horizon)


@functools.partial(jax.jit, static_argnames=("n_episodes", "horizon"))
def _sim_batch_jit(keys, models, policies, n_episodes, horizon):
    return jax.vmap(lambda k, m, p: _sim_core(k, m, p, n_episodes, horizon))(keys, models, policies)


def _as_sim_model(model: POMDP) -> POMDP:
    return model.as_jax(jnp.result_type(float))


def simulate(key, model: POMDP, policy: Policy, n_episodes: int = 1000, horizon: int = 200) -> SimResult:
    """Run ``n_episodes`` episodes of ``policy`` in ``model`` (unbatched); see module doc.

    The model is validated (``ModelError``) and must have as many states as the policy's vectors.
    """
    if not isinstance(model, POMDP):
        raise TypeError(f"simulate: expected a POMDP, got {type(model).__name__}")
    check(model)
    _check_policy(model, policy, batched=False)
    return _sim_jit(key, _as_sim_model(model), policy, int(n_episodes), int(horizon))


def simulate_batch(key, models: POMDP, policies: Policy, n_episodes: int = 1000, horizon: int = 200) -> SimResult:
    """``simulate`` for a stacked batch of models and their policies (leading axis N), one jit.

    Model i uses ``jax.random.split(key, N)[i]``. Results carry a leading axis N.
    """
    n = models.batch_shape[0] if models.batch_shape else 0
    if len(models.batch_shape) != 1:
        raise ValueError(f"simulate_batch: expected one leading batch axis, got batch shape {models.batch_shape}")
    for i in range(n):
        check(jax.tree_util.tree_map(lambda x, i=i: np.asarray(x[i]), models),
              source=f"{models.name or 'model'} (batch index {i})")
    _check_policy(models, policies, batched=True)
    return _sim_batch_jit(jax.random.split(key, n), _as_sim_model(models), policies, int(n_episodes), int(horizon))


def _check_policy(model: POMDP, policy: Policy, batched: bool):
    shp = np.shape(policy.alphas)
    want = (model.batch_shape[0],) if batched else ()
    if len(shp) != len(want) + 2 or shp[:-2] != want or shp[-1] != model.n_states:
        raise ValueError(f"simulate: policy alphas have shape {shp}, expected {want + ('K', model.n_states)} "
                         f"for a model with {model.n_states} states")
    if int(np.max(np.asarray(policy.actions))) >= model.n_actions or int(np.min(np.asarray(policy.actions))) < 0:
        raise ValueError(f"simulate: policy actions out of range [0, {model.n_actions})")
