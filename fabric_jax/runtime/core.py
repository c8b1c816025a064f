"""FABRIC's Algorithm 1 on the host, in numpy: ABPS policy selection per task, state-belief
update and action choice per decision, type-belief update per task, persisted type belief.

Everything here is numpy (microseconds for the user-study sizes: 12 states, 5 actions,
14 observation classes, 16 types, 20 policies), so the first decision needs no JIT compile.
The formulas are ``fabric_jax.online`` with ``xp=numpy``: the very definitions the offline
code (``fabric_jax.solvers.belief``, ``fabric_jax.abps``) runs with ``xp=jax.numpy``, so the
deployed robot is the evaluated one, recoveries included:

- state belief: b'(s') ∝ O[a, s', z] Σ_s T[a, s, s'] b(s). An observation impossible
  under b (P(z | b, a) = 0) moves to the smoothed posterior (the states that can emit z),
  or keeps the prediction if no state can emit z; an unusable belief is replaced by b0.
  Both are reported as ``recovered``.
- action: the action of argmax_k α_k · b over the valid vectors (policy lookup), or a
  depth-limited expectimax lookahead whose leaves are valued by the policy (``Lookahead``).
- type belief (log space): prior ← log((1-h) β + h/n); post = prior + Σ_l log P(code_l | τ, π);
  steps impossible under every type are skipped; if the posterior vanishes it restarts from
  the uniform prior with the same evidence, else resets to uniform.
- selection: the heuristics "ei", "pi", "greedy", "ucb", "thompson" on a Gaussian
  performance model (mu, sigma); "thompson" draws its type with the agent's numpy generator.

The first decision of a task takes b0 as the belief before it and "idle" (or action 0) as the
action before it.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import time
from pathlib import Path

import numpy as np

from fabric_jax import online, online_search
from fabric_jax.artifacts.export import ArtifactError, Artifacts, atomic_write_bytes, load_artifacts, pack_bits

__all__ = [
    "belief_update",
    "policy_lookup",
    "Lookahead",
    "selection_scores",
    "select_policy",
    "type_belief_update",
    "apply_hazard",
    "Decision",
    "FabricAgent",
    "STATE_SCHEMA_VERSION",
    "SELECTION_METHODS",
]

SELECTION_METHODS = online.SCORE_METHODS
STATE_SCHEMA_VERSION = 1


# --------------------------------------------------------------------------- state belief and action


def belief_update(model, belief, action: int, obs: int, floor: float = online.DEFAULT_FLOOR):
    """(b' (S,), P(z | b, a), recovered) with ``fabric_jax.online.belief_update``'s recoveries.

    model: T (A,S,S), O (A,S,Z), b0 (S,) (a ``ModelTables``); belief (S,); action, obs: ints.
    """
    T = np.asarray(model.T, np.float64)
    out = online.belief_update(T, np.asarray(model.O, np.float64), np.asarray(model.b0, np.float64),
                               np.asarray(belief, np.float64), int(action), int(obs), floor=floor, xp=np)
    return out.belief, float(out.prob_obs), bool(out.recovered)


def policy_lookup(alphas, actions, valid, belief):
    """(action, value, vector index) of the best valid alpha vector at ``belief``."""
    a, v, k = online.policy_lookup(np.asarray(alphas), np.asarray(actions), np.asarray(valid, bool),
                                   np.asarray(belief), xp=np)
    return int(a), float(v), int(k)


def _rows_matmul(X, W, chunk: int = 256):
    """X @ W in row blocks: small products stay single-threaded in BLAS, which on a loaded CPU
    is several times faster than the threaded large product (and never waits on other cores)."""
    if X.shape[0] <= chunk:
        return X @ W
    return np.concatenate([X[i:i + chunk] @ W for i in range(0, X.shape[0], chunk)])


class Lookahead:
    """Depth-limited expectimax over (action, observation) with policy-valued leaves, within a budget.

    Q_d(b, a) = b·r_a + γ Σ_z P(z | b, a) V_{d-1}(b'_{a,z}), V_0(b) = max_k α_k · b: the formulas
    of ``fabric_jax.online_search`` (the offline ``solvers.lookahead``'s), with ``xp=numpy``,
    only the kept branches expanded (``compact``) and row-blocked products. Iterative
    deepening from depth 1 to ``max_depth``; a deeper pass starts only if its predicted cost
    (1.5 × the last pass × A·Z) fits the remaining ``budget_s``, and is dropped if the budget
    runs out before all its root actions are done. Branches with P(z | parent, a) <= ``eps``
    (1e-12) are not expanded.
    """

    def __init__(self, model, policy, budget_s: float = 0.03, max_depth: int = 3, eps: float = 1e-12):
        valid = np.asarray(policy.valid, bool)
        self.tables = online_search.search_tables(
            model.T, model.O, model.R, model.gamma, np.asarray(policy.alphas, np.float64)[valid], None, eps)
        self.gamma = self.tables.gamma
        self.budget_s = float(budget_s)
        self.max_depth = int(max_depth)
        self.A, self.Z, self.S = self.tables.O_azs.shape

    def _q_root(self, child, keep, b, a, depth):
        """Q_depth(b, a) for one root action (b: (S,); child (1, A, Z, S), keep (1, A, Z): b's children)."""
        v = online_search.child_values(self.tables, child[:, a], keep[:, a], depth - 1, xp=np,
                                       matmul=_rows_matmul, compact=True)  # (1, Z)
        return float(online_search.backup(self.tables, b[None], v[:, None], r=self.tables.r[a:a + 1], xp=np,
                                          matmul=_rows_matmul)[0, 0])

    def decide(self, belief):
        """(action, value, stats{depth, elapsed_s, aborted, q (A,)}) for one belief (S,).

        Depth 1 always completes; a deeper pass is computed one root action at a time and
        dropped (the previous depth answers) if the budget runs out before it completes.
        """
        t0 = time.perf_counter()
        b = np.asarray(belief, np.float64)
        child, keep = online_search.children(self.tables, b[None], xp=np, compact=True)
        best, depth, last, aborted = None, 0, 0.0, False
        for d in range(1, self.max_depth + 1):
            elapsed = time.perf_counter() - t0
            if best is not None and elapsed + 1.5 * last * self.A * self.Z > self.budget_s:
                break
            s = time.perf_counter()
            q = np.empty(self.A)
            for a in range(self.A):
                q[a] = self._q_root(child, keep, b, a, d)
                if d > 1 and time.perf_counter() - t0 > self.budget_s and a < self.A - 1:
                    aborted = True
                    break
            if aborted:
                break
            last = time.perf_counter() - s
            best, depth = q, d
        a = int(np.argmax(best))
        return a, float(best[a]), {"depth": depth, "elapsed_s": time.perf_counter() - t0, "aborted": aborted,
                                   "q": best}


# --------------------------------------------------------------------------- ABPS


def selection_scores(method, belief, mu, sigma, rng=None, ucb_c=1.0, pi_margin=0.25):
    """Scores [n_policies] of a heuristic (``fabric_jax.online.selection_scores``); pick the argmax.

    "thompson" draws its type from the belief with ``rng`` (a numpy Generator; fresh if None).
    """
    if method not in SELECTION_METHODS:
        raise ValueError(f"unknown selection method {method!r}; choose one of {SELECTION_METHODS}")
    b = np.asarray(belief, np.float64)
    tau = None
    if method == "thompson":
        rng = rng if rng is not None else np.random.default_rng()
        tau = int(rng.choice(len(b), p=b / b.sum()))
    return online.selection_scores(method, b, np.asarray(mu, np.float64), np.asarray(sigma, np.float64),
                                   ucb_c=ucb_c, pi_margin=pi_margin, tau=tau, xp=np)


def select_policy(method, belief, mu, sigma, rng=None, **kw) -> int:
    """Index of the policy the heuristic picks (ties to the lowest index)."""
    return int(np.argmax(selection_scores(method, belief, mu, sigma, rng, **kw)))


def _lse(x):
    return float(online.logsumexp(np.asarray(x, np.float64), xp=np))


def apply_hazard(log_belief, hazard):
    """log((1 - h) β + h / n), ``fabric_jax.online.apply_hazard``."""
    return online.apply_hazard(np.asarray(log_belief, np.float64), float(hazard), xp=np)


def type_belief_update(log_probs, log_belief, policy: int, codes, hazard=0.0):
    """(log posterior [n_types], recovery 0/1/2) by ``fabric_jax.online.type_belief_update``.

    log_probs (n_policies, n_types, n_codes); codes: this task's ABPS codes (a sequence of ints).
    """
    c = np.asarray(codes, np.int64).reshape(-1)
    u = online.type_belief_update(np.asarray(log_probs, np.float64), np.asarray(log_belief, np.float64),
                                  np.int64(policy), c, np.ones(c.shape, bool), float(hazard), xp=np)
    return u.log_belief, int(u.recovery)


# --------------------------------------------------------------------------- the agent


@dataclasses.dataclass(frozen=True)
class Decision:
    """One decision: what was chosen, from what, why, how fast."""

    t: float
    action: str
    action_index: int
    reason: str
    obs: tuple[bool, ...]
    obs_class: int
    abps_code: int
    belief: tuple[float, ...]
    policy: str
    policy_index: int
    task: int
    step: int
    method: str  # "lookup" | "lookahead" | "cancel"
    value: float | None  # None for a forced cancel
    recovered: bool
    latency_ms: float
    depth: int = 0

    def record(self, type_belief=None) -> dict:
        d = dataclasses.asdict(self)
        d["obs"] = list(self.obs)
        d["belief"] = list(self.belief)
        if type_belief is not None:
            d["type_belief"] = list(type_belief)
        return d

    def line(self) -> dict:
        return {"t": self.t, "action": self.action, "reason": self.reason, "latency_ms": round(self.latency_ms, 4),
                "policy": self.policy, "task": self.task, "step": self.step}


class FabricAgent:
    """The FABRIC loop's state: type belief, current policy and state belief, this task's codes.

    Not thread-safe on its own; the runtime serialises calls.
    """

    def __init__(self, artifacts: Artifacts, *, method: str = "ei", lookahead: bool = False,
                 lookahead_budget_s: float = 0.03, lookahead_depth: int = 3, state_file=None, seed: int = 0):
        if artifacts.coding is None:
            raise ArtifactError("coding.json", "<file>", "the runtime needs the observation coding tables; export with coding=")
        if method not in SELECTION_METHODS:
            raise ValueError(f"unknown selection method {method!r}; choose one of {SELECTION_METHODS}")
        self.art = artifacts
        self.method = method
        self.rng = np.random.default_rng(seed)
        self.mu = artifacts.abps["mu"]
        self.sigma = artifacts.abps["sigma"]
        self.log_probs = artifacts.abps["obs_log_probs"]
        self.hazard = float(artifacts.abps.get("hazard", 0.0))
        self.n_obs = len(artifacts.coding.observables)
        self.lookaheads = ([Lookahead(m, p, lookahead_budget_s, lookahead_depth) for m, p in zip(artifacts.models, artifacts.policies)]
                           if lookahead else None)
        self.state_file = Path(state_file) if state_file is not None else None
        self.log_type_belief = np.full(len(artifacts.type_names), -math.log(len(artifacts.type_names)))
        self.tasks_completed = 0
        if self.state_file is not None and self.state_file.exists():
            self._load_state()
        self.task = -1  # index of the open task, -1 when none
        self.policy_index = -1
        self.belief = None
        self.last_action = None
        self.codes: list[int] = []
        self.step = 0

    # ---------------------------------------------------------------- persistence

    def _export_id(self) -> str:
        return self.art.manifest["files"]["abps.npz"]["sha256"]

    def _load_state(self):
        f = self.state_file
        name = str(f)
        try:
            d = json.loads(f.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ArtifactError(name, "<json>", f"unreadable state file ({e})") from None
        if not isinstance(d, dict) or d.get("schema_version") != STATE_SCHEMA_VERSION:
            raise ArtifactError(name, "schema_version", f"is {d.get('schema_version') if isinstance(d, dict) else d!r}, expected {STATE_SCHEMA_VERSION}")
        if d.get("type_names") != list(self.art.type_names):
            raise ArtifactError(name, "type_names", "the state file's types differ from the export's (another library?)")
        lb = d.get("log_belief")
        if not isinstance(lb, list) or len(lb) != len(self.art.type_names) or not all(
                x is None or (isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x <= 1e-9) for x in lb):
            raise ArtifactError(name, "log_belief", f"expected {len(self.art.type_names)} log-probabilities (null for -inf)")
        arr = np.array([-np.inf if x is None else float(x) for x in lb])
        if not np.isfinite(_lse(arr)) or abs(_lse(arr)) > 1e-6:
            raise ArtifactError(name, "log_belief", "does not sum to one")
        tc = d.get("tasks_completed")
        if not isinstance(tc, int) or isinstance(tc, bool) or tc < 0:
            raise ArtifactError(name, "tasks_completed", f"is {tc!r}, expected a non-negative integer")
        self.log_type_belief, self.tasks_completed = arr, tc

    def save_state(self):
        if self.state_file is None:
            return
        d = {
            "schema_version": STATE_SCHEMA_VERSION,
            "kind": "fabric_runtime_state",
            "export": self._export_id(),
            "type_names": list(self.art.type_names),
            "log_belief": [None if not np.isfinite(x) else float(x) for x in self.log_type_belief],
            "tasks_completed": self.tasks_completed,
            "updated": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
        atomic_write_bytes(self.state_file, (json.dumps(d, indent=1) + "\n").encode())

    # ---------------------------------------------------------------- Algorithm 1

    @property
    def type_belief(self) -> np.ndarray:
        return np.exp(self.log_type_belief)

    @property
    def in_task(self) -> bool:
        return self.task >= 0

    def start_task(self) -> dict:
        """Select the task's policy (ABPS) and reset the state belief. Ends an open task first."""
        if self.in_task:
            self.end_task()
        self.policy_index = select_policy(self.method, self.type_belief, self.mu, self.sigma, self.rng)
        m = self.art.models[self.policy_index]
        self.belief = m.b0.copy()
        a0 = m.actions.index("idle") if "idle" in m.actions else 0
        self.last_action = a0
        self.codes = []
        self.step = 0
        self.task = self.tasks_completed
        return {"event": "task_start", "task": self.task, "policy": self.art.names[self.policy_index],
                "policy_index": self.policy_index, "type_belief": self.type_belief.tolist()}

    def end_task(self) -> dict:
        """Update the type belief from this task's codes, persist it, close the task."""
        if not self.in_task:
            raise RuntimeError("no task is open")
        self.log_type_belief, recovery = type_belief_update(
            self.log_probs, self.log_type_belief, self.policy_index, self.codes, self.hazard)
        self.tasks_completed += 1
        out = {"event": "task_end", "task": self.task, "policy": self.art.names[self.policy_index],
               "steps": len(self.codes), "recovery": recovery, "type_belief": self.type_belief.tolist(),
               "most_likely_type": self.art.type_names[int(np.argmax(self.log_type_belief))]}
        self.task = -1
        self.save_state()
        return out

    def decide(self, obs, t: float, reason: str, force_cancel: bool = False) -> Decision:
        """One decision step: update the state belief with ``obs`` (n booleans), choose an action."""
        t0 = time.perf_counter()
        if not self.in_task:
            self.start_task()
        code = pack_bits(obs)
        z = int(self.art.coding.class_of_code[code])
        c = int(self.art.coding.abps_code_of_code[code])
        i = self.policy_index
        m, p = self.art.models[i], self.art.policies[i]
        self.belief, _, recovered = belief_update(m, self.belief, self.last_action, z)
        depth = 0
        if force_cancel and "cancel" in m.actions:
            a, value, how = m.actions.index("cancel"), None, "cancel"
        elif self.lookaheads is not None:
            a, value, st = self.lookaheads[i].decide(self.belief)
            how, depth = "lookahead", st["depth"]
        else:
            a, value, _ = policy_lookup(p.alphas, p.actions, p.valid, self.belief)
            how = "lookup"
        self.last_action = a
        self.codes.append(c)
        self.step += 1
        name = m.actions[a] if m.actions else str(a)
        return Decision(
            t=float(t), action=name, action_index=a, reason=reason, obs=tuple(bool(x) for x in obs), obs_class=z,
            abps_code=c, belief=tuple(float(x) for x in self.belief), policy=self.art.names[i], policy_index=i,
            task=self.task, step=self.step, method=how, value=value, recovered=recovered,
            latency_ms=(time.perf_counter() - t0) * 1e3, depth=depth,
        )

    @classmethod
    def open(cls, export_dir, **kw) -> "FabricAgent":
        return cls(load_artifacts(export_dir), **kw)
