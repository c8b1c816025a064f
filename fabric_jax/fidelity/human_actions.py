"""The original simulation study's logged human actions, and the likelihood of a human action model on them.

``human_action_counts()`` reads the shipped counts (``data/sim_exp4_human_actions.json``): how often each
simulated human of the original chose each action in each of its states, per (policy, type) cell of the
simulation study, rebuilt from the published per-step logs (``results/exp4_training/exp4_parts/*/raw_data.csv``
of cangorur/human_robot_collaboration, GPL-3.0; ``benchmarks/bench_human_likelihood.py --raw-dir`` rebuilds
it). ``action_loglik(pi, counts, cells)`` is the mean log-likelihood per action (nats) of an action
distribution on a subset of the cells (``metrics.cell_split``'s fit or held-out half).

Numpy in, float out (host-side model choice; the actions' distribution comes from ``humans.model``).
"""

from __future__ import annotations

import json
from importlib import resources

import numpy as np

__all__ = ["HUMAN_ACTIONS_FILE", "HumanActionCounts", "human_action_counts", "load_human_action_counts",
           "action_loglik"]

HUMAN_ACTIONS_FILE = "sim_exp4_human_actions.json"


class HumanActionCounts:
    """counts: (n_policies, n_types, S, A) int64 actions logged per (policy, type, human state, action);
    policy_names, type_names, state_names, action_names: the axes' labels."""

    def __init__(self, counts, policy_names, type_names, state_names, action_names):
        self.counts = np.asarray(counts, np.int64)
        self.policy_names = tuple(policy_names)
        self.type_names = tuple(type_names)
        self.state_names = tuple(state_names)
        self.action_names = tuple(action_names)

    @property
    def n_actions_logged(self) -> int:
        return int(self.counts.sum())


def load_human_action_counts(path) -> HumanActionCounts:
    """Read and check a counts file (see the module docstring); errors name the file and field."""
    from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES

    doc = json.loads(open(path).read()) if not hasattr(path, "read_text") else json.loads(path.read_text())
    for k in ("counts", "policy_names", "type_names", "state_names", "action_names"):
        if k not in doc:
            raise ValueError(f"{path}: field {k!r} missing")
    c = np.asarray(doc["counts"])
    want = (len(doc["policy_names"]), len(doc["type_names"]), len(doc["state_names"]), len(doc["action_names"]))
    if c.shape != want:
        raise ValueError(f"{path}: counts of shape {c.shape} (expected {want} from the name lists)")
    if not np.issubdtype(c.dtype, np.integer) or (c < 0).any():
        raise ValueError(f"{path}: counts must be non-negative integers")
    if tuple(doc["state_names"]) != HUMAN_STATES or tuple(doc["action_names"]) != HUMAN_ACTIONS:
        raise ValueError(f"{path}: state_names/action_names {doc['state_names']}/{doc['action_names']} differ from "
                         f"humans.spec ({list(HUMAN_STATES)}/{list(HUMAN_ACTIONS)})")
    return HumanActionCounts(c, doc["policy_names"], doc["type_names"], doc["state_names"], doc["action_names"])


def human_action_counts() -> HumanActionCounts:
    """The shipped counts of the original's simulation study (27,592 actions, 14 policies x 10 types)."""
    return load_human_action_counts(resources.files("fabric_jax.fidelity").joinpath("data", HUMAN_ACTIONS_FILE))


def action_loglik(pi, counts, cells=None) -> float:
    """Mean log-likelihood per logged action (nats) of the action distribution ``pi``.

    pi: (n_types, S, A) the probability of each *carried-out* action per type and state (for the simulation
    study's humans ``humans.model.executed_action_probs`` of their ``pi``); counts: (n_policies, n_types, S, A);
    cells: (n_policies, n_types) bool, the cells counted (default all). A logged action of probability 0 gives
    -inf (the model cannot produce it). Raises ValueError on shapes that disagree or no action counted.
    """
    pi = np.asarray(pi, np.float64)
    c = np.asarray(counts, np.float64)
    if c.ndim != 4 or pi.shape != c.shape[1:]:
        raise ValueError(f"action_loglik: pi of shape {pi.shape} vs counts {c.shape} (expected pi = counts[1:])")
    if not np.all(np.isfinite(pi)) or (pi < 0).any():
        raise ValueError("action_loglik: pi has negative or non-finite entries")
    if cells is not None:
        cells = np.asarray(cells, bool)
        if cells.shape != c.shape[:2]:
            raise ValueError(f"action_loglik: cells of shape {cells.shape} (expected {c.shape[:2]})")
        c = c * cells[:, :, None, None]
    per = c.sum(0)  # (n_types, S, A)
    n = per.sum()
    if n <= 0:
        raise ValueError("action_loglik: no logged action in the cells given")
    with np.errstate(divide="ignore"):
        logp = np.where(per > 0, np.log(np.where(per > 0, pi, 1.0)), 0.0)
    return float((per * logp).sum() / n)
