"""The original simulation study's logged human actions, and the likelihood of a human action model on them.

``human_action_counts()`` reads the shipped counts (``data/sim_exp4_human_actions.json``): how often each
simulated human of the original chose each action in each of its states, per (policy, type) cell of the
simulation study, rebuilt from the published per-step logs (``results/exp4_training/exp4_parts/*/raw_data.csv``
of cangorur/human_robot_collaboration, GPL-3.0; ``benchmarks/bench_human_likelihood.py --raw-dir`` rebuilds
it). ``action_loglik(pi, counts, cells)`` is the mean log-likelihood per action (nats) of an action
distribution on a subset of the cells (``metrics.cell_split``'s fit or held-out half).

``human_action_sequences()`` reads the same actions in order, one sequence of (state, action) per task
(``data/sim_exp4_human_sequences.json``; its counts are the shipped counts), and ``sequence_loglik`` scores a
human that acts on a belief (``humans.model.human_belief``, ``HumanConfig.belief_weight``) on them: such a
human's action depends on its history, not only on its state, which the counts cannot score.

Numpy in, float out (host-side model choice; the actions' distribution comes from ``humans.model``; the
sequences' likelihood runs that model's belief in one jitted scan).
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["HUMAN_ACTIONS_FILE", "HUMAN_SEQUENCES_FILE", "HumanActionCounts", "human_action_counts",
           "load_human_action_counts", "action_loglik", "HumanActionSequences", "human_action_sequences",
           "load_human_action_sequences", "sequence_loglik"]

HUMAN_ACTIONS_FILE = "sim_exp4_human_actions.json"
HUMAN_SEQUENCES_FILE = "sim_exp4_human_sequences.json"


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


def _read_logged(path, data_field: str) -> dict:
    """The JSON document of a shipped log file (counts or sequences): ``data_field`` and the four name lists
    present, the state and action names those of ``humans.spec``; errors name the file and field."""
    from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES

    doc = json.loads(path.read_text() if hasattr(path, "read_text") else Path(path).read_text())
    for k in (data_field, "policy_names", "type_names", "state_names", "action_names"):
        if k not in doc:
            raise ValueError(f"{path}: field {k!r} missing")
    if tuple(doc["state_names"]) != HUMAN_STATES or tuple(doc["action_names"]) != HUMAN_ACTIONS:
        raise ValueError(f"{path}: state_names/action_names {doc['state_names']}/{doc['action_names']} differ from "
                         f"humans.spec ({list(HUMAN_STATES)}/{list(HUMAN_ACTIONS)})")
    return doc


def load_human_action_counts(path) -> HumanActionCounts:
    """Read and check a counts file (see the module docstring); errors name the file and field."""
    doc = _read_logged(path, "counts")
    c = np.asarray(doc["counts"])
    want = (len(doc["policy_names"]), len(doc["type_names"]), len(doc["state_names"]), len(doc["action_names"]))
    if c.shape != want:
        raise ValueError(f"{path}: counts of shape {c.shape} (expected {want} from the name lists)")
    if not np.issubdtype(c.dtype, np.integer) or (c < 0).any():
        raise ValueError(f"{path}: counts must be non-negative integers")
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


class HumanActionSequences:
    """The logged human actions in order, one row per task: policy, type: (N,) int the cell; states, actions:
    (N, L) int the state each action was taken in and the action, padded with -1 after the task's last;
    policy_names, type_names, state_names, action_names: the axes' labels."""

    def __init__(self, policy, type_, states, actions, policy_names, type_names, state_names, action_names):
        self.policy = np.asarray(policy, np.int64)
        self.type = np.asarray(type_, np.int64)
        self.states = np.asarray(states, np.int64)
        self.actions = np.asarray(actions, np.int64)
        self.policy_names = tuple(policy_names)
        self.type_names = tuple(type_names)
        self.state_names = tuple(state_names)
        self.action_names = tuple(action_names)

    @property
    def mask(self):
        """(N, L) bool: a logged step."""
        return self.actions >= 0

    def counts(self):
        """(n_policies, n_types, S, A) the actions per (cell, state, action): the layout of ``HumanActionCounts``."""
        c = np.zeros((len(self.policy_names), len(self.type_names), len(self.state_names), len(self.action_names)),
                     np.int64)
        m = self.mask
        pp = np.broadcast_to(self.policy[:, None], m.shape)[m]
        tt = np.broadcast_to(self.type[:, None], m.shape)[m]
        np.add.at(c, (pp, tt, self.states[m], self.actions[m]), 1)
        return c


def load_human_action_sequences(path) -> HumanActionSequences:
    """Read and check a sequences file: ``tasks`` a list of [policy, type, s_0, a_0, s_1, a_1, ...] (indices in
    the name lists); errors name the file, field and task."""
    from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES

    doc = _read_logged(path, "tasks")
    tasks = doc["tasks"]
    if not tasks:
        raise ValueError(f"{path}: field 'tasks' is empty")
    lim = (len(doc["policy_names"]), len(doc["type_names"]))
    n_s, n_a = len(HUMAN_STATES), len(HUMAN_ACTIONS)
    L = max((len(t) - 2) // 2 for t in tasks)
    states = np.full((len(tasks), L), -1, np.int64)
    actions = np.full((len(tasks), L), -1, np.int64)
    pol = np.zeros(len(tasks), np.int64)
    typ = np.zeros(len(tasks), np.int64)
    for i, t in enumerate(tasks):
        if len(t) < 4 or len(t) % 2 or not all(isinstance(x, int) for x in t):
            raise ValueError(f"{path}: tasks[{i}] = {t[:6]}... (expected [policy, type, s, a, ...] of ints)")
        p, ty, sa = t[0], t[1], np.asarray(t[2:], np.int64).reshape(-1, 2)
        if not (0 <= p < lim[0] and 0 <= ty < lim[1]) or (sa[:, 0] < 0).any() or (sa[:, 0] >= n_s).any() \
                or (sa[:, 1] < 0).any() or (sa[:, 1] >= n_a).any():
            raise ValueError(f"{path}: tasks[{i}] has an index out of range: {t}")
        pol[i], typ[i] = p, ty
        states[i, :len(sa)], actions[i, :len(sa)] = sa[:, 0], sa[:, 1]
    return HumanActionSequences(pol, typ, states, actions, doc["policy_names"], doc["type_names"],
                                doc["state_names"], doc["action_names"])


def human_action_sequences() -> HumanActionSequences:
    """The shipped sequences of the original's simulation study (5,616 tasks, the 27,592 actions counted)."""
    return load_human_action_sequences(resources.files("fabric_jax.fidelity").joinpath("data", HUMAN_SEQUENCES_FILE))


def sequence_loglik(Q, T, temperature, epsilon, belief_weight, seqs: HumanActionSequences, cells=None) -> float:
    """Mean log-likelihood per logged action (nats) of sampler humans acting on a belief, on whole sequences.

    Q: (n_types, A, S) the action values the humans act on; T: (n_types, A, S, S) their own tables (the belief's
    prediction, ``humans.model.predict_belief``); temperature, epsilon: the softmax noise; belief_weight: the
    weight off the known state (``humans.model.human_belief``; 0 = the state-only model ``action_loglik`` scores
    on the counts); cells: (n_policies, n_types) bool, the cells counted (default all). Each task starts with
    the belief in TaskHuman (``humans.model.start_task``); the belief moves by the logged (carried-out) action, the
    chosen one not being logged (they differ only for a warnRobot carried out as an idle). The probability of a
    logged action is that of the carried-out one (``humans.model.executed_action_probs``).
    """
    Q = jnp.asarray(Q, jnp.float32)
    T = jnp.asarray(T, jnp.float32)
    if Q.ndim != 3 or T.ndim != 4 or T.shape[:3] != Q.shape or Q.shape[0] != len(seqs.type_names):
        raise ValueError(f"sequence_loglik: Q {Q.shape} / T {T.shape} (expected (n_types={len(seqs.type_names)}, "
                         f"A, S) and (n_types, A, S, S))")
    w = float(belief_weight)
    if not 0.0 <= w < 1.0:
        raise ValueError(f"sequence_loglik: belief_weight {belief_weight!r} (expected in [0, 1))")
    keep = np.ones(len(seqs.policy), bool)
    if cells is not None:
        cells = np.asarray(cells, bool)
        if cells.shape != (len(seqs.policy_names), len(seqs.type_names)):
            raise ValueError(f"sequence_loglik: cells of shape {cells.shape} (expected "
                             f"{(len(seqs.policy_names), len(seqs.type_names))})")
        keep = cells[seqs.policy, seqs.type]
    mask = seqs.mask[keep]
    if not mask.any():
        raise ValueError("sequence_loglik: no logged action in the cells given")
    tot = _sequence_logp(Q, T, jnp.float32(temperature), jnp.float32(epsilon), jnp.float32(w),
                         jnp.asarray(seqs.type[keep]), jnp.asarray(seqs.states[keep]), jnp.asarray(seqs.actions[keep]),
                         jnp.asarray(mask))
    return float(np.asarray(tot, np.float64).sum() / mask.sum())


@jax.jit
def _sequence_logp(Q, T, temperature, epsilon, w, types, states, actions, mask):
    """(N,) the summed log-probabilities of each task's logged actions (``sequence_loglik``)."""
    from fabric_jax.humans import model as hm
    from fabric_jax.humans.spec import state as state_index

    S = Q.shape[-1]
    start = jax.nn.one_hot(state_index("TaskHuman"), S, dtype=jnp.float32)

    def one(ty, st, ac, m):
        def body(pred, x):
            s, a, valid = x
            s = jnp.maximum(s, 0)
            a = jnp.maximum(a, 0)
            b = hm.human_belief(pred, s, w)  # w = 0: all on s
            p = hm.belief_action_probs(Q[ty], b, temperature, epsilon)
            p = hm.executed_action_probs(jnp.broadcast_to(p, (S, p.shape[0])), hm.MC_SAMPLER_RULES)[s]
            lp = jnp.log(p[a])  # -inf: the model cannot produce the logged action
            return jnp.where(valid, hm.predict_belief(b, T[ty], a), pred), jnp.where(valid, lp, 0.0)

        _, lp = jax.lax.scan(body, start, (st, ac, m))
        return lp.sum()

    return jax.vmap(one)(types, states, actions, mask)
