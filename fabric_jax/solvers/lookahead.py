"""Online lookahead: depth-limited exact expectimax over the belief tree, alpha vectors at the leaves.

The formulas (expansion over unnormalised beliefs, eps cut-off, backup, policy-valued leaves)
are ``fabric_jax.online_search``, the very code the numpy runtime runs; here they run with
``xp=jax.numpy`` as fixed-shape batched programs, one per depth (dropped branches are zero
rows). From a belief b, depth d:

    V_0(b)    = max_k alpha_k . b                       (the offline policy's value)
    Q_d(b, a) = r_a . b + gamma * sum_z P(z|b,a) V_{d-1}(b'_{a,z})
    V_d(b)    = max_a Q_d(b, a)

The tree has (A Z)^d leaves (A=5, Z=14: 70 at depth 1, 4,900 at depth 2, 343,000 at depth 3).
``Lookahead`` compiles depths 0..max_depth at construction, times them, and
at each decision deepens iteratively while the predicted cost of the next depth
fits in the wall-clock budget; it returns the deepest completed depth's action.

This module imports only jax and numpy (the runtime must stay small).
"""

from __future__ import annotations

import math
import time
from functools import partial
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import online, online_search, struct
from fabric_jax.models.pomdp import POMDP
from fabric_jax.solvers.policy import Policy

__all__ = [
    "LookaheadTables",
    "make_tables",
    "prune_alphas",
    "lookahead_q",
    "lookahead_value",
    "Decision",
    "Lookahead",
    "simulate_controller",
]


@struct.dataclass
class LookaheadTables:
    """What the search needs, as arrays (a pytree: one compile serves every model/policy of equal shapes).

    The fields of ``fabric_jax.online_search.SearchTables`` plus the leaf vectors' actions.
    """

    T_flat: Any  # (S, A*S): T_flat[s, a*S + s'] = T[a, s, s']
    O_azs: Any  # (A, Z, S): O_azs[a, z, s'] = O[a, s', z]
    r: Any  # (A, S) expected reward sum_s' T R
    gamma: Any  # () discount
    alphas: Any  # (K, S) leaf vectors
    actions: Any  # (K,) int32 their actions
    valid: Any  # (K,) bool
    eps: Any  # () observation-probability cut-off

    @property
    def n_actions(self) -> int:
        return int(np.shape(self.O_azs)[0])

    @property
    def n_obs(self) -> int:
        return int(np.shape(self.O_azs)[1])

    @property
    def n_states(self) -> int:
        return int(np.shape(self.r)[-1])


def prune_alphas(alphas: np.ndarray, actions: np.ndarray, valid: np.ndarray):
    """Drop invalid, duplicate and pointwise-dominated vectors (max_k alpha_k . b is unchanged on the simplex).

    Returns ``(alphas (K', S), actions (K',))`` as numpy, the order of first occurrence kept.
    """
    alphas = np.asarray(alphas, dtype=np.float64)
    actions = np.asarray(actions)
    idx = np.nonzero(np.asarray(valid, dtype=bool))[0]
    if idx.size == 0:
        raise ValueError("prune_alphas: policy has no valid alpha vector")
    a, act = alphas[idx], actions[idx]
    # j dominates i if a_j >= a_i everywhere; of identical vectors keep the first.
    ge = np.all(a[None, :, :] >= a[:, None, :], axis=-1)  # ge[i, j]: a_j >= a_i
    eq = ge & ge.T
    order = np.arange(len(a))
    dominated = np.any(ge & ~eq, axis=1) | np.any(eq & (order[None, :] < order[:, None]), axis=1)
    keep = ~dominated
    return a[keep], act[keep]


def make_tables(model: POMDP, policy: Policy, eps: float = 1e-6, capacity: int | None = None,
                prune: bool = True, dtype=jnp.float32) -> LookaheadTables:
    """Build the search tables of an unbatched model and policy.

    ``capacity`` pads the leaf vectors to a fixed count (so policies of one library
    share a compile); default: the number kept after pruning.
    """
    T = np.asarray(model.T, dtype=np.float64)
    O = np.asarray(model.O, dtype=np.float64)
    R = np.asarray(model.R, dtype=np.float64)
    if T.ndim != 3 or O.ndim != 3:
        raise ValueError(f"make_tables: expected one unbatched model, got T {T.shape}, O {O.shape}")
    A, S, _ = T.shape
    alphas = np.asarray(policy.alphas)
    if alphas.ndim != 2 or alphas.shape[1] != S:
        raise ValueError(f"make_tables: policy alphas have shape {alphas.shape}, model has S={S} (expected (K, {S}))")
    pa = np.asarray(policy.actions)
    valid = np.asarray(policy.valid, bool)
    bad = np.nonzero(valid & ((pa < 0) | (pa >= A)))[0]
    if bad.size:
        raise ValueError(f"make_tables: alpha vector {int(bad[0])} has action {int(pa[bad[0]])}, model has actions 0..{A - 1}")
    bad = np.nonzero(valid & ~np.all(np.isfinite(alphas), axis=-1))[0]
    if bad.size:
        raise ValueError(f"make_tables: alpha vector {int(bad[0])} has non-finite entries")
    if prune:
        a, act = prune_alphas(alphas, pa, policy.valid)
    else:
        v = np.asarray(policy.valid, bool)
        a, act = np.asarray(alphas, np.float64)[v], pa[v]
    k = len(a)
    cap = k if capacity is None else int(capacity)
    if cap < k:
        raise ValueError(f"make_tables: {k} alpha vectors kept, capacity {cap} is smaller")
    a_pad = np.zeros((cap, S)); a_pad[:k] = a
    act_pad = np.zeros(cap, np.int32); act_pad[:k] = act
    valid = np.zeros(cap, bool); valid[:k] = True
    T_flat, O_azs, r = online_search.search_arrays(T, O, R, xp=np)
    if not (0.0 <= eps < 1.0):
        raise ValueError(f"make_tables: eps={eps} (expected 0 <= eps < 1)")
    return LookaheadTables(
        T_flat=jnp.asarray(T_flat, dtype), O_azs=jnp.asarray(O_azs, dtype), r=jnp.asarray(r, dtype),
        gamma=jnp.asarray(float(np.asarray(model.gamma)), dtype),
        alphas=jnp.asarray(a_pad, dtype), actions=jnp.asarray(act_pad), valid=jnp.asarray(valid),
        eps=jnp.asarray(eps, dtype),
    )


# --------------------------------------------------------------------------- the search (pure JAX)


def lookahead_q(tab: LookaheadTables, belief, depth: int):
    """Q_depth(b, a) for every action, (A,). belief: (S,), normalised. depth >= 1 (static).

    Depth >= 3 is computed one root action at a time (lax.map) to bound memory.
    """
    b = belief[None, :]
    if depth <= 2:
        return online_search.q_values(tab, b, depth, xp=jnp)[0]
    ch = online_search.children(tab, b, xp=jnp)[0][0]  # (A, Z, S)

    def per_action(xs):
        child_a, r_a = xs
        v = online_search.values(tab, child_a, depth - 1, xp=jnp)  # (Z,)
        return online_search.backup(tab, b, v[None, None, :], r=r_a[None, :], xp=jnp)[0, 0]

    return jax.lax.map(per_action, (ch, tab.r))


def lookahead_value(tab: LookaheadTables, belief, depth: int):
    """(action, value) of the depth-``depth`` search at a normalised belief (S,). depth 0 = offline policy."""
    if depth == 0:
        a, v, _ = online.policy_lookup(tab.alphas, tab.actions, tab.valid, belief, xp=jnp)  # the runtime's lookup
        return a.astype(jnp.int32), v
    q = lookahead_q(tab, belief, depth)
    a = jnp.argmax(q)
    return a.astype(jnp.int32), q[a]


def _root(tab: LookaheadTables, belief, depth: int):
    """Jitted entry: (action, value, q (A,)) at ``depth``; q is the leaf-policy value broadcast at depth 0."""
    if depth == 0:
        a, v = lookahead_value(tab, belief, 0)
        return a, v, jnp.full((tab.n_actions,), v)
    q = lookahead_q(tab, belief, depth)
    a = jnp.argmax(q)
    return a.astype(jnp.int32), q[a], q


# --------------------------------------------------------------------------- the runtime object


class Decision(NamedTuple):
    """One decision. action: int; value: float (search value at b); q: (A,) action values of the
    deepest completed depth; depth: that depth (0 = offline policy lookup); elapsed_s: wall time;
    budget_s: the budget it ran under."""

    action: int
    value: float
    q: np.ndarray
    depth: int
    elapsed_s: float
    budget_s: float


class Lookahead:
    """The online decision function: iterative deepening under a wall-clock budget.

    Construction compiles depths 0..max_depth and runs each ``warmup_runs`` times to
    learn its cost; ``decide`` then runs depth 0..min_depth unconditionally and each
    further depth only while elapsed + predicted cost <= budget, returning the
    deepest completed depth's action. Costs are updated from every run (the max of
    the warm-up worst case and a decaying average of observed times).
    """

    def __init__(self, model: POMDP, policy: Policy, *, max_depth: int = 2, budget_s: float = 0.02,
                 eps: float = 1e-6, min_depth: int = 1, capacity: int | None = None, warmup_runs: int = 3,
                 device=None):
        if max_depth < 0 or min_depth < 0 or min_depth > max_depth:
            raise ValueError(f"Lookahead: need 0 <= min_depth ({min_depth}) <= max_depth ({max_depth})")
        if not (budget_s > 0 and math.isfinite(budget_s)):
            raise ValueError(f"Lookahead: budget_s={budget_s} (expected a positive number of seconds)")
        self.max_depth, self.min_depth, self.budget_s = int(max_depth), int(min_depth), float(budget_s)
        self.eps = float(eps)
        self.capacity = capacity
        self.device = device if device is not None else jax.devices("cpu")[0]
        self.n_states = model.n_states
        self._fns: dict[int, Callable] = {d: jax.jit(partial(_root, depth=d)) for d in range(self.max_depth + 1)}
        self.cost_s: dict[int, float] = {}
        self.set_policy(model, policy)
        self._warmup(np.asarray(model.b0, np.float32), max(1, int(warmup_runs)))

    def set_policy(self, model: POMDP, policy: Policy) -> None:
        """Switch model/policy (ABPS picks one per task). Same shapes (incl. capacity) reuse the compile."""
        if model.n_states != self.n_states:
            raise ValueError(f"Lookahead.set_policy: model has {model.n_states} states, search built for {self.n_states}")
        tab = make_tables(model, policy, self.eps, capacity=self.capacity)
        self.tables = jax.device_put(tab, self.device)

    def _warmup(self, b0: np.ndarray, runs: int) -> None:
        b = jax.device_put(b0, self.device)
        for d, fn in self._fns.items():
            jax.block_until_ready(fn(self.tables, b))  # compile
            ts = []
            for _ in range(runs):
                t0 = time.perf_counter()
                jax.block_until_ready(fn(self.tables, b))
                ts.append(time.perf_counter() - t0)
            self.cost_s[d] = max(ts)
        self._warm_cost = dict(self.cost_s)

    def _check_belief(self, belief) -> np.ndarray:
        b = np.asarray(belief, dtype=np.float32)
        if b.shape != (self.n_states,):
            raise ValueError(f"Lookahead.decide: belief has shape {b.shape}, expected ({self.n_states},)")
        if not np.all(np.isfinite(b)) or np.any(b < 0):
            raise ValueError(f"Lookahead.decide: belief has negative or non-finite entries: {b}")
        total = float(b.sum())
        if total <= 0:
            raise ValueError("Lookahead.decide: belief sums to 0")
        return b / total

    def decide(self, belief, budget_s: float | None = None) -> Decision:
        """Best action at ``belief`` (S,) within ``budget_s`` seconds (default: the constructor's)."""
        t0 = time.perf_counter()
        budget = self.budget_s if budget_s is None else float(budget_s)
        b = jax.device_put(self._check_belief(belief), self.device)
        best = None
        for d in range(self.max_depth + 1):
            if d > self.min_depth and (time.perf_counter() - t0) + self.cost_s[d] > budget:
                break
            ts = time.perf_counter()
            a, v, q = jax.block_until_ready(self._fns[d](self.tables, b))
            dt = time.perf_counter() - ts
            self.cost_s[d] = max(self._warm_cost[d], 0.9 * self.cost_s[d] + 0.1 * dt, dt)
            best = (int(a), float(v), np.asarray(q), d)
        a, v, q, d = best
        return Decision(a, v, q, d, time.perf_counter() - t0, budget)

    __call__ = decide


# --------------------------------------------------------------------------- simulation (for tests and benchmarks)


def simulate_controller(key, model: POMDP, decide: Callable, n_episodes: int, horizon: int):
    """Discounted returns (n_episodes,) of a pure-JAX controller ``decide(belief (S,)) -> action`` in ``model``.

    Each episode draws s_0 ~ b0, then per step a = decide(b), s' ~ T[a,s], z ~ O[a,s'],
    reward R[a,s,s'] discounted by gamma^t, and the belief update of ``fabric_jax.online``. Episode i
    uses ``fold_in(key, i)``, so two controllers run with the same key share their
    random streams (common random numbers).
    """
    m = model.as_jax()
    logT, logO, logb0 = jnp.log(m.T), jnp.log(m.O), jnp.log(m.b0)

    def episode(k):
        k0, k = jax.random.split(k)
        s0 = jax.random.categorical(k0, logb0)

        def step(carry, kt):
            s, b, disc, ret = carry
            a = decide(b)
            k1, k2 = jax.random.split(kt)
            s2 = jax.random.categorical(k1, logT[a, s])
            z = jax.random.categorical(k2, logO[a, s2])
            ret = ret + disc * m.R[a, s, s2]
            b2 = online.belief_update(m.T, m.O, m.b0, b, a, z, xp=jnp).belief
            return (s2, b2, disc * m.gamma, ret), None

        init = (s0, m.b0, jnp.asarray(1.0, m.b0.dtype), jnp.asarray(0.0, m.b0.dtype))
        (_, _, _, ret), _ = jax.lax.scan(step, init, jax.random.split(k, horizon))
        return ret

    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n_episodes))
    return jax.vmap(episode)(keys)
