"""Supervised fitting of T and O from state-labelled sequences: counts with a Dirichlet prior.

The prior of each row is Dirichlet(strength * base_row), centred on the current
model, so ``strength`` is the number of pseudo-observations the base model is
worth. The posterior mean is returned; rows keep the base's zero structure
(counts outside the support are reported, not used), so the fitted model stays
valid for the solvers. The effective sample size of a row is strength + counts.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from fabric_jax.learning.sequences import Sequences
from fabric_jax.models.pomdp import POMDP, check

__all__ = ["SupervisedFit", "count_transitions", "fit_supervised"]


@dataclasses.dataclass(frozen=True)
class SupervisedFit:
    model: POMDP
    ess_T: Any  # (A, S) effective sample size per T row
    ess_O: Any  # (A, S) effective sample size per O row
    outside_support_T: int  # transitions seen that the base model forbids (ignored)
    outside_support_O: int


def count_transitions(seqs: Sequences, n_states: int, n_actions: int, n_obs: int):
    """Counts C_T[a, s, s'] and C_O[a, s', z] over the unmasked steps."""
    if seqs.states is None:
        raise ValueError("supervised fitting needs labelled states (Sequences.states is None)")
    a = np.asarray(seqs.actions)
    z = np.asarray(seqs.obs)
    m = np.asarray(seqs.mask)
    s = np.asarray(seqs.states)
    s0, s1 = s[:, :-1][m], s[:, 1:][m]
    a, z = a[m], z[m]
    CT = np.zeros((n_actions, n_states, n_states))
    CO = np.zeros((n_actions, n_states, n_obs))
    np.add.at(CT, (a, s0, s1), 1.0)
    np.add.at(CO, (a, s1, z), 1.0)
    return CT, CO


def fit_supervised(base: POMDP, seqs: Sequences, strength: float = 10.0, keep_support: bool = True) -> SupervisedFit:
    """Posterior-mean T and O given labelled sequences and a Dirichlet prior centred on ``base``."""
    if not strength > 0:
        raise ValueError(f"strength must be > 0 (got {strength})")
    base = base.as_numpy()
    CT, CO = count_transitions(seqs, base.n_states, base.n_actions, base.n_obs)
    out_T = out_O = 0
    if keep_support:
        out_T = int(CT[base.T == 0].sum())
        out_O = int(CO[base.O == 0].sum())
        CT = np.where(base.T > 0, CT, 0.0)
        CO = np.where(base.O > 0, CO, 0.0)
    post_T = strength * base.T + CT
    post_O = strength * base.O + CO
    T = post_T / post_T.sum(-1, keepdims=True)
    O = post_O / post_O.sum(-1, keepdims=True)
    model = check(base.replace(T=T, O=O, name=(base.name or "model") + "+fit"))
    return SupervisedFit(model=model, ess_T=strength + CT.sum(-1), ess_O=strength + CO.sum(-1),
                         outside_support_T=out_T, outside_support_O=out_O)
