"""ABPS policy selection: score every library policy under the type belief and pick one.

Definitions (beta: the type belief, probabilities [n_types]; F: the performance
model's CDF; mu, sigma: its mean / std tables [n_types, n_policies]):

- EU(pi) = sum_tau beta(tau) E[U | tau, pi]  (expected utility under the belief)
- U^beta = max_pi EU(pi)  (BPR's U-bar: the best utility the belief promises today)
- ``"ei"``  expected improvement as FABRIC / BPR-EI and DESIGN.md state it:
  EI(pi) = sum_tau beta(tau) (1 - F(U^beta | tau, pi)), the belief-weighted
  probability that pi does better than the best current expectation. (BPR writes
  it as the integral over targets U^+ in [U^beta, U^max] of the PI density, which
  is this; the original code summed the Gaussian pdf on a 100-point grid from
  U^beta to max(mu)+max(sigma) with sigma+2, an approximation of it. We use the
  closed form and the model's sigma.)
- ``"pi"``  probability of improvement over a raised target:
  PI(pi) = sum_tau beta(tau) (1 - F(U^+ | tau, pi)), U^+ = U^beta + xi (U^max - U^beta),
  U^max = max_{tau,pi} (mu + sigma), xi = ``config.pi_margin`` in [0, 1] (scale-free).
- ``"greedy"``  EU(pi).
- ``"ucb"``  EU(pi) + c * sd_beta(pi), sd_beta the std of U under the belief mixture
  (within-type sigma plus between-type spread); c = ``config.ucb_c``.
- ``"thompson"``  draw tau ~ beta, score mu[tau, :] (BPR's belief sampling).
- ``"random"``  a uniformly random policy.
- ``"fixed"``  ``config.fixed_policy`` always.
- ``"oracle"``  argmax_pi mu[config.true_type, pi] (the best library policy for the true type).

Ties go to the lowest index (deterministic; the original added 1e-5 noise).
``method`` is a static string: one compile per method; everything else may be traced.
The scores of "ei", "pi", "greedy", "ucb" and "thompson" are ``fabric_jax.online.selection_scores``
(shared with the numpy runtime); the CDF is the performance model's (Gaussian or ECDF).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from fabric_jax import online
from fabric_jax.abps.observation_model import ObservationModel
from fabric_jax.abps.performance import PerformanceModel, cdf_table, is_traced
from fabric_jax.abps.type_belief import type_belief_update

__all__ = [
    "METHODS",
    "SelectionConfig",
    "policy_scores",
    "select_policy",
    "update_and_select_within_task",
    "WithinTaskInfo",
]

METHODS = ("ei", "pi", "greedy", "ucb", "thompson", "random", "fixed", "oracle")


class SelectionConfig(NamedTuple):
    """Parameters of the heuristics (pytree leaves, so they may be traced / vmapped).

    fixed_policy: policy of "fixed"; true_type: type of "oracle" (-1 = unknown, refused);
    ucb_c: UCB exploration weight; pi_margin: xi of "pi", in [0, 1].
    """

    fixed_policy: Any = 0
    true_type: Any = -1
    ucb_c: Any = 1.0
    pi_margin: Any = 0.25


def _check_method(method: str):
    if method not in METHODS:
        raise ValueError(f"select_policy: unknown method {method!r}; choose one of {METHODS}")


def _check_inputs(method, belief, pm: PerformanceModel, config: SelectionConfig):
    if jnp.shape(belief)[-1:] != (pm.n_types,):
        raise ValueError(
            f"select_policy: belief has shape {jnp.shape(belief)}, the performance model has "
            f"{pm.n_types} types"
        )
    concrete = lambda x: not is_traced(x)  # noqa: E731
    if method == "oracle" and concrete(config.true_type):
        tt = int(config.true_type)
        if not 0 <= tt < pm.n_types:
            raise ValueError(
                f"select_policy('oracle'): config.true_type={tt} must name one of the {pm.n_types} types"
            )
    if method == "fixed" and concrete(config.fixed_policy):
        fp = int(config.fixed_policy)
        if not 0 <= fp < pm.n_policies:
            raise ValueError(
                f"select_policy('fixed'): config.fixed_policy={fp} outside the {pm.n_policies} policies"
            )


def u_beta(pm: PerformanceModel, belief):
    """U^beta = max_pi sum_tau beta(tau) mu(tau, pi), scalar."""
    return online.improvement_target("ei", jnp.asarray(belief, jnp.float32), pm.mu, pm.sigma, xp=jnp)


def policy_scores(method: str, key, belief, pm: PerformanceModel, t=0, config: SelectionConfig = SelectionConfig()):
    """Score of every policy under the belief, [n_policies] float32; the selection is its argmax.

    belief: [n_types] probabilities; key: PRNG key (used by "thompson", "random");
    t: task index (accepted for a uniform signature; no current method depends on it).
    """
    _check_method(method)
    b = jnp.asarray(belief, jnp.float32)
    n_p = pm.n_policies
    if method in online.SCORE_METHODS:
        tau = jax.random.categorical(key, jnp.log(b)) if method == "thompson" else None
        return online.selection_scores(
            method, b, pm.mu, pm.sigma, ucb_c=jnp.asarray(config.ucb_c, jnp.float32),
            pi_margin=jnp.asarray(config.pi_margin, jnp.float32), tau=tau, cdf=lambda u: cdf_table(pm, u), xp=jnp)
    if method == "random":
        return jax.random.uniform(key, (n_p,))
    if method == "fixed":
        return jax.nn.one_hot(config.fixed_policy, n_p, dtype=jnp.float32)
    # oracle
    return pm.mu[jnp.asarray(config.true_type, jnp.int32)]


def select_policy(method: str, key, belief, pm: PerformanceModel, t=0,
                  config: SelectionConfig = SelectionConfig()):
    """The policy index (int32 scalar) that ``method`` picks for the next task. Jittable with
    ``method`` static; vmappable over keys, beliefs and configs."""
    _check_method(method)
    _check_inputs(method, belief, pm, config)
    return jnp.argmax(policy_scores(method, key, belief, pm, t, config)).astype(jnp.int32)


class WithinTaskInfo(NamedTuple):
    switched: Any  # bool: the policy changed at this boundary
    scores: Any  # [n_policies] scores under the updated belief
    belief: Any  # BeliefInfo of the segment's update


def update_and_select_within_task(
    method: str,
    key,
    obs_model: ObservationModel,
    pm: PerformanceModel,
    log_belief,
    current_policy,
    codes,
    mask=None,
    t=0,
    config: SelectionConfig = SelectionConfig(),
    switch_margin=0.0,
):
    """At a subtask boundary: fold the segment since the last boundary into the belief and re-select.

    log_belief: the belief at the last boundary (or task start, after the task's
    hazard); codes, mask: [L] the steps of this segment, all under ``current_policy``.
    Folding segments one by one equals updating from the task's prefix (products
    of likelihoods), so no hazard is applied here: the human does not change
    mid-task. The policy changes only if the best score beats the current
    policy's by more than ``switch_margin`` (hysteresis against thrashing).
    Returns (log_belief [n_types], policy int32, WithinTaskInfo).
    """
    _check_method(method)
    lb, binfo = type_belief_update(obs_model, log_belief, current_policy, codes, mask, hazard=0.0)
    b = jnp.exp(lb)
    _check_inputs(method, b, pm, config)
    s = policy_scores(method, key, b, pm, t, config)
    best = jnp.argmax(s).astype(jnp.int32)
    cur = jnp.asarray(current_policy, jnp.int32)
    switch = (best != cur) & (s[best] > s[cur] + switch_margin)
    pol = jnp.where(switch, best, cur).astype(jnp.int32)
    return lb, pol, WithinTaskInfo(switched=switch, scores=s, belief=binfo)
