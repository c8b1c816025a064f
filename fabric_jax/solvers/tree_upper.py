"""A certified upper bound at b0 by best-first search of the exact belief tree below it (AO*/HSVI-style), host numpy.

The tree below b0 is exact: node n (depth d, normalised belief b_n, reached with probability P_n from b0) has a
child per action-observation pair p = a Z + o, b_{n,p} = normalise(O[a, :, o] * (b_n T[a])), reached with
P(o | b_n, a). Its upper value

    U(n) = min(U_leaf(n), max_a [ b_n . r_a + gamma sum_o P(o | b_n, a) U(n, a, o) ])   (expanded nodes)

is an upper bound on V*(b_n) wherever every leaf's U_leaf is (a Bellman backup of upper bounds is one; the min of
two is one), and it never rises (a child's value only falls). The leaves read the informed bounds of
``delayed_bound`` (tables computed once, e.g. by ``pbvi.prepare``):

- FIB at b_n, and the j = 0 read of the k-step vectors (``delayed_value`` at b_n: the relaxation that tells s_t at
  t + k, t >= d); k = 4 costs (A Z)^3 A S multiply-adds a read (user study 2.1e7), so it is done only at the
  children of the action that is greedy on the upper bound ("refined"), the only ones that can lower U(root);
- the j >= 1 reads, cheap: the same recursion started at the ancestor m of depth d - j and restricted to the
  path m -> n, sum_s b_m(s) (...)[path, ...] / P(path | b_m): the relaxation that tells s_t at t + k for t >= m
  (and never s_{t < m}). Its information contains the real agent's at every time (the history, with the states
  before m irrelevant given s_m by the Markov property), so it bounds V*(b_n) from above; j = k - 1 costs A S a
  read (the last level only), j = k - 2 (A Z) A S, ...

Search: repeatedly descend from b0 along the upper-greedy action (only its subtree can lower U(root)'s max) to the
child whose subtree holds the leaf of largest weighted excess P gamma^d (U_leaf - L) (``best``, backed up over the
greedy children), expand that leaf (its A Z children, cheap reads, L from a lower bound's alpha vectors), refine
the greedy action's children (repeated while the greedy action changes to one not yet refined), back up U, L and
``best`` along the path. U(root) is certified at every moment and non-increasing in the node budget.

    res = search_upper(T, O, r, gamma, b0, Qf, [W2, W3, W4], alphas, max_nodes=200_000, time_limit=600)

User-study A-POMDP (12 states, A Z = 70, gamma 0.98), ``pbvi.prepare``'s tables k = 2, 3, 4 (140.696 at b0), L from
the 2,400 CPU s solve's 15,208 vectors (139.168 at b0), 2-core VM at load 3-7 (2026-12-20): U(b0) 140.661 at 1e3
nodes (4 CPU s), 140.619 at 8.9e3 (35 s), 140.587 at 3.6e4 (141 s), 140.565 at 1.4e5 (566 s), 140.549 at 2.9e5
(1,110 s), 140.542 at 4e5 (1,454 s; 5,714 expansions, 84,322 four-step reads, depth 19, 3.3 GB peak RSS with
the tables): about -0.013 per doubling of the nodes; the gap (U - L) / L crosses 1 % near 2e5 nodes (0.987 % at
4e5). The full-depth lookahead over the same bound stopped at 140.659 (depth 2, 4,900 reads). The gap left sits in
the greedy subtree's leaves at depths 3-4 (90 CPU s: 0.93 of the 1.43 at depth 3, 0.41 at depth 4).
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple, Sequence

import numpy as np

__all__ = ["SearchResult", "search_upper", "group_read", "full_read", "DEFAULT_SEARCH_NODES"]

DEFAULT_SEARCH_NODES = 100_000
_BLOCK_ELEMS = 1 << 21  # (rows, A, N) elements of one block of a full read's deepest level


class SearchResult(NamedTuple):
    """upper: U(b0) at the end (an upper bound on V*(b0)); start: U_leaf(b0) (the informed bound at b0, before any
    expansion); lower: the tree's backed-up lower value at b0 (the alpha vectors' lookahead, a lower bound);
    nodes, expansions, refined (j = 0 reads done), max_depth; seconds (the clock's); trace: (nodes, seconds,
    upper) at the start, at every doubling of the node count and at the end; crossed: the largest L - U_leaf of a
    node where both were read (<= 0 up to rounding; L is then kept at most U); frontier: per depth d of the
    upper-greedy subtree's leaves (d, leaves, sum P gamma^d (U - L), sum P gamma^d): where the root's gap sits."""

    upper: float
    start: float
    lower: float
    nodes: int
    expansions: int
    refined: int
    max_depth: int
    seconds: float
    trace: tuple
    crossed: float = float("-inf")
    frontier: tuple = ()


def group_read(ws: Sequence[np.ndarray], gamma: float, bm: np.ndarray, H: int, j: int) -> np.ndarray:
    """The recursion of the k-step vectors ws (k = len(ws), w_l (P^(l-1), A, S)) from levels k down to j + 1 at
    the P consecutive prefixes H P + p (p = 0..P-1, prefix length j >= 1) of an ancestor's belief(s) bm (S,) or
    (S, N): values (P,) or (P, N), unnormalised (divide by P(path | b_m) for the normalised bound)."""
    k = len(ws)
    A, S = ws[0].shape[1:]
    P = ws[1].shape[0] if k > 1 else None
    if not 1 <= j <= k - 1:
        raise ValueError(f"group_read: j={j} (expected 1 <= j <= k - 1 = {k - 1})")
    Z = P // A
    val = None
    for lev in range(k, j, -1):
        n_sub = P ** (lev - 1 - j)
        lo = H * P * n_sub
        w = ws[lev - 1][lo: lo + P * n_sub]  # (P n_sub, A, S)
        q = w.reshape(-1, S) @ bm  # (P n_sub A,) or (P n_sub A, N)
        q = q.reshape((P * n_sub, A) + bm.shape[1:])
        if val is not None:
            q = q + gamma * val.reshape((P * n_sub, A, Z) + bm.shape[1:]).sum(axis=2)
        val = q.max(axis=1)
    return val


def full_read(ws: Sequence[np.ndarray], gamma: float, B: np.ndarray) -> np.ndarray:
    """``delayed_bound.delayed_value`` on the host at beliefs B (N, S) -> (N,), in blocks of the first pair (the
    deepest level's (rows, A, N) product at most ``_BLOCK_ELEMS`` elements a block)."""
    k = len(ws)
    w1 = ws[0][0]  # (A, S)
    q1 = B @ w1.T  # (N, A)
    if k == 1:
        return q1.max(axis=1)
    A, S = w1.shape
    P = ws[1].shape[0]
    Z = P // A
    N = B.shape[0]
    Bt = np.ascontiguousarray(B.T)
    v2 = np.empty((P, N), B.dtype)
    per = max(1, _BLOCK_ELEMS // max(1, P ** (k - 2) * A * N))  # first pairs per block
    for p0 in range(0, P, per):
        n1 = min(per, P - p0)
        val = None
        for lev in range(k, 1, -1):
            n_sub = P ** (lev - 2)
            w = ws[lev - 1][p0 * n_sub: (p0 + n1) * n_sub]
            q = (w.reshape(-1, S) @ Bt).reshape(n1 * n_sub, A, N)
            if val is not None:
                q = q + gamma * val.reshape(n1 * n_sub, A, Z, N).sum(axis=2)
            val = q.max(axis=1)
        v2[p0: p0 + n1] = val
    q1 = q1 + gamma * v2.T.reshape(N, A, Z).sum(axis=-1)
    return q1.max(axis=1)


class FullReader:
    """``full_read`` of one table's vectors, prepared for many reads (same values up to float rounding, about a
    third of the work on the user study's k = 4 vectors): at the deepest level an action whose vector is below
    another's at every state (same later pairs) never attains the max over actions (beliefs are >= 0), so it is
    dropped; where one action is left the level is linear in the belief and is folded into the level above
    (w_(k-1)[h', a'] += gamma sum_o w_k[h' a' o, a*]). User study k = 4: 2.23 of 5 actions left a row on
    average, 37 % of its rows linear. ``read(B)``: B (N, S) -> (N,)."""

    def __init__(self, ws: Sequence[np.ndarray], gamma: float):
        self.gamma = float(gamma)
        self.k = k = len(ws)
        w1 = ws[0]
        A, S = w1.shape[1:]
        self.A, self.S = A, S
        if k == 1:
            self.ws = (w1,)
            return
        P = ws[1].shape[0]
        self.Z = P // A
        wk = ws[-1]  # (H, A, S)
        H = wk.shape[0]
        keep = np.ones((H, A), bool)
        for a in range(A):
            for a2 in range(A):
                if a2 != a:  # a2 at least a everywhere (ties: the lower index stays)
                    keep[:, a] &= ~((wk[:, a2] >= wk[:, a]).all(-1) & ((wk[:, a2] > wk[:, a]).any(-1) | (a2 < a)))
        n_keep = keep.sum(1)
        lin = n_keep == 1
        prev = np.array(ws[-2], copy=True).reshape(H // self.Z, S)  # rows (h', a') of level k - 1
        a_star = np.argmax(keep, axis=1)
        hl = np.nonzero(lin)[0]
        np.add.at(prev, hl // self.Z, self.gamma * wk[hl, a_star[hl]])
        self.ws = tuple(ws[:-2]) + (prev.reshape(ws[-2].shape),)
        self.H = H
        self.groups = []  # per count c >= 2 of actions left: (rows (n,), vectors (n c, S) row-major)
        for c in range(2, A + 1):
            hc = np.nonzero(n_keep == c)[0]
            if len(hc):
                cols = np.nonzero(keep[hc])[1].reshape(len(hc), c).T  # (c, n): the i-th action left per row
                self.groups.append((hc, np.ascontiguousarray(wk[hc[None, :], cols].reshape(c * len(hc), S)), c))

    def read(self, B: np.ndarray, block: int = 16) -> np.ndarray:
        B = np.asarray(B)
        if B.shape[0] > block:
            return np.concatenate([self.read(B[i: i + block], block) for i in range(0, B.shape[0], block)])
        g, A, S = self.gamma, self.A, self.S
        N = B.shape[0]
        if self.k == 1:
            return (B @ self.ws[0][0].T).max(axis=1)
        val = None
        if self.groups:
            val = np.zeros((N, self.H), B.dtype)  # the level-k values of the rows not folded (folded: 0)
            for hc, Wg, c in self.groups:
                q, n = B @ Wg.T, len(hc)  # (N, c n): blocks of n, one per action left
                m = q[:, :n]
                for i in range(1, c):
                    m = np.maximum(m, q[:, i * n: (i + 1) * n])
                val[:, hc] = m
        for lev in range(self.k - 1, 0, -1):
            q = B @ self.ws[lev - 1].reshape(-1, S).T  # (N, rows A)
            q = q.reshape(N, -1, A)
            if val is not None:
                q = q + g * val.reshape(N, q.shape[1], A, self.Z).sum(axis=3)
            val = q.max(axis=2)
        return val[:, 0]


class _Tree:
    """Fixed-capacity node arrays (host)."""

    def __init__(self, cap: int, S: int, A: int, dt):
        self.bel = np.zeros((cap, S), dt)
        self.par = np.full(cap, -1, np.int64)
        self.pair = np.zeros(cap, np.int64)
        self.depth = np.zeros(cap, np.int64)
        self.prob = np.zeros(cap, dt)  # P(o | parent's belief, a)
        self.weight = np.zeros(cap, dt)  # P(path) gamma^depth
        self.rb = np.zeros((cap, A), dt)  # b . r_a
        self.uleaf = np.zeros(cap, dt)
        self.u = np.zeros(cap, dt)
        self.lleaf = np.zeros(cap, dt)
        self.lo = np.zeros(cap, dt)
        self.best = np.zeros(cap, dt)  # largest weighted excess of a leaf in the greedy subtree
        self.bestleaf = np.zeros(cap, np.int64)
        self.child0 = np.full(cap, -1, np.int64)
        self.refined = np.zeros(cap, bool)
        self.n = 0


def search_upper(T, O, r, gamma, b0, Qf, tables: Sequence[Sequence[np.ndarray]], alphas=None, *,
                 max_nodes: int = DEFAULT_SEARCH_NODES, time_limit: float | None = None,
                 clock: Callable[[], float] = time.perf_counter, refine_k: int | None = None,
                 dtype=np.float64, log: Callable[[str], None] | None = None,
                 refine_read: Callable[[np.ndarray], np.ndarray] | None = None,
                 refine_min_prob: float = 0.0) -> SearchResult:
    """Best-first search of the belief tree below b0 (module docstring): T (A, S, S'), O (A, S', Z), r (A, S)
    expected rewards, b0 (S,), Qf (A, S) FIB, ``tables``: the delayed-state vectors (``delayed_vectors``' tuples)
    of each k >= 2 to read (any subset; [] reads FIB alone), ``alphas`` (K, S) lower-bound vectors (None: the
    blind lower bound min_s r / (1 - gamma)). Stops after ``max_nodes`` nodes (the budget; an expansion adds A Z)
    or ``time_limit`` seconds of ``clock``. ``refine_k``: the table whose j = 0 read refines the greedy children
    (default the largest k given; k <= 3 reads are cheap and done at every child); the greedy children reached
    with probability below ``refine_min_prob`` are refined only once one of them is the leaf to expand (0: all at
    once, batched). ``refine_read``: a replacement for that read (B (N, S) -> (N,), e.g. jitted). Returns
    ``SearchResult``."""
    T, O, r, Qf, b0 = (np.asarray(x, dtype) for x in (T, O, r, Qf, b0))
    gamma = float(gamma)
    A, S, _ = T.shape
    Z = O.shape[-1]
    P = A * Z
    if not (isinstance(max_nodes, (int, np.integer)) and max_nodes >= 1):
        raise ValueError(f"search_upper: max_nodes={max_nodes!r} (expected an int >= 1)")
    if time_limit is not None and not time_limit > 0:
        raise ValueError(f"search_upper: time_limit={time_limit!r} (expected > 0 seconds or None)")
    if not 0.0 <= refine_min_prob <= 1.0:
        raise ValueError(f"search_upper: refine_min_prob={refine_min_prob!r} (expected a probability in [0, 1])")
    tabs = {}
    for ws in tables:
        k = len(ws)
        if k < 2 or ws[0].shape != (1, A, S) or ws[-1].shape != (P ** (k - 1), A, S):
            raise ValueError(f"search_upper: a table's vectors have shapes {[w.shape for w in ws]} (expected "
                             f"(P^(l-1), A, S) for l = 1..k, k >= 2, with A={A}, S={S}, P={P})")
        tabs[k] = tuple(np.asarray(w, dtype) for w in ws)
    readers = {k: FullReader(ws, gamma) for k, ws in tabs.items()}
    rk = max(tabs) if refine_k is None and tabs else refine_k
    if rk is not None and rk not in tabs:
        raise ValueError(f"search_upper: refine_k={refine_k} (expected one of the tables' k: {sorted(tabs)})")
    al = None if alphas is None else np.asarray(alphas, dtype)
    blind_lo = float(np.min(r)) / (1.0 - gamma)
    cap = int(max_nodes)
    tr = _Tree(cap, S, A, dtype)
    TO = np.einsum("axy,ayo->aoxy", T, O).reshape(P, S, S)  # (p, s, s')
    t0 = clock()

    def lower_leaf(B):
        return np.full(B.shape[0], blind_lo, dtype) if al is None else (B @ al.T).max(axis=1)

    def cheap(n, B, pr):
        """The leaf bounds of node n's P children (beliefs B (P, S), probabilities pr (P,)) without j = 0 reads
        of the refining table."""
        u = (B @ Qf.T).max(axis=1)
        for k, ws in tabs.items():
            if k != rk:  # cheap enough at every child
                u = np.minimum(u, readers[k].read(B))
            m, ratio, H, path = n, 1.0, 0, []
            for j in range(1, k):  # ancestor m at depth d(child) - j; path m -> n of j - 1 pairs
                if j > 1:
                    if tr.par[m] < 0:
                        break
                    path.insert(0, tr.pair[m])
                    ratio *= tr.prob[m]
                    m = tr.par[m]
                    H = 0
                    for p in path:
                        H = H * P + p
                if j == 1 and k == rk and k >= 4:
                    continue  # the j = 1 read of the big table costs a full pass: refined children get j = 0
                v = group_read(ws, gamma, tr.bel[m], H, j)  # (P,), unnormalised by P(path m -> child | b_m)
                den = ratio * pr
                ok = den > 0
                u = np.where(ok, np.minimum(u, v / np.where(ok, den, 1.0)), u)
        return u

    def add_children(n):
        c0 = tr.n
        if c0 + P > cap:
            return False
        b = tr.bel[n]
        tau = (b @ T)[:, None, :] * np.transpose(O, (0, 2, 1))  # (A, Z, S')
        tau = tau.reshape(P, S)
        pr = tau.sum(axis=1)
        ok = pr > 0
        B = np.where(ok[:, None], tau / np.where(ok, pr, 1.0)[:, None], 0.0)
        idx = slice(c0, c0 + P)
        tr.bel[idx] = B
        tr.par[idx] = n
        tr.pair[idx] = np.arange(P)
        tr.depth[idx] = tr.depth[n] + 1
        tr.prob[idx] = pr
        tr.weight[idx] = tr.weight[n] * gamma * pr
        tr.rb[idx] = B @ r.T
        u = np.where(ok, cheap(n, B, pr), 0.0)
        lo = np.where(ok, lower_leaf(B), 0.0)
        stats["crossed"] = max(stats["crossed"], float(np.max(lo - u)))  # > 0 beyond rounding: a bound is wrong
        lo = np.minimum(lo, u)
        tr.uleaf[idx] = tr.u[idx] = u
        tr.lleaf[idx] = tr.lo[idx] = lo
        tr.best[idx] = tr.weight[idx] * (u - lo)
        tr.bestleaf[idx] = np.arange(c0, c0 + P)
        tr.refined[idx] = ~ok  # impossible children need no read
        tr.child0[n] = c0
        tr.n = c0 + P
        return True

    stats = {"refined": 0, "crossed": -np.inf}

    def refine(cs):
        cs = cs[~tr.refined[cs]]
        if len(cs) and rk is not None:
            v = (readers[rk].read(tr.bel[cs]) if refine_read is None
                 else np.asarray(refine_read(tr.bel[cs]), dtype))
            tr.uleaf[cs] = np.minimum(tr.uleaf[cs], v)
            tr.u[cs] = np.minimum(tr.u[cs], tr.uleaf[cs])
            stats["crossed"] = max(stats["crossed"], float(np.max(tr.lleaf[cs] - tr.u[cs])))
            tr.lo[cs] = np.minimum(tr.lo[cs], tr.u[cs])
            tr.best[cs] = tr.weight[cs] * (tr.u[cs] - tr.lo[cs])
            stats["refined"] += len(cs)
        tr.refined[cs] = True

    def q_values(n):
        c = tr.child0[n] + np.arange(P)
        pr = tr.prob[c].reshape(A, Z)
        qu = tr.rb[n] + gamma * (pr * tr.u[c].reshape(A, Z)).sum(axis=1)
        ql = tr.rb[n] + gamma * (pr * tr.lo[c].reshape(A, Z)).sum(axis=1)
        return qu, ql

    def settle(n):
        """Refine the greedy action's children until the greedy action's are all refined; U, L, best of n."""
        while True:
            qu, ql = q_values(n)
            a = int(np.argmax(qu))
            cs = tr.child0[n] + a * Z + np.arange(Z)
            now = cs[~tr.refined[cs] & (tr.prob[cs] >= refine_min_prob)]
            if not len(now):
                break
            refine(now)
        tr.u[n] = min(tr.uleaf[n], float(qu[a]))
        tr.lo[n] = min(max(tr.lleaf[n], float(ql.max())), tr.u[n])
        i = int(np.argmax(tr.best[cs]))
        tr.best[n], tr.bestleaf[n] = tr.best[cs[i]], tr.bestleaf[cs[i]]

    # the root
    tr.bel[0] = b0
    tr.weight[0] = 1.0
    tr.rb[0] = b0 @ r.T
    u0 = float((b0 @ Qf.T).max())
    for k, ws in tabs.items():
        u0 = min(u0, float(readers[k].read(b0[None])[0]))
    tr.uleaf[0] = tr.u[0] = u0
    tr.lleaf[0] = tr.lo[0] = min(float(lower_leaf(b0[None])[0]), u0)
    tr.refined[0] = True
    tr.n = 1
    trace = [(1, clock() - t0, u0)]
    expansions, max_depth = 0, 0
    while tr.n + P <= cap and (time_limit is None or clock() - t0 < time_limit):
        leaf = int(tr.bestleaf[0]) if tr.child0[0] >= 0 else 0
        if not tr.refined[leaf]:  # a child left unrefined (refine_min_prob) that now leads: read it first
            refine(np.array([leaf]))
            m = int(tr.par[leaf])
        elif tr.child0[leaf] >= 0 or not add_children(leaf):
            break
        else:
            expansions += 1
            max_depth = max(max_depth, int(tr.depth[leaf]) + 1)
            m = leaf
        while m >= 0:  # back up the path
            settle(m)
            m = int(tr.par[m])
        if tr.n >= 2 * trace[-1][0]:  # at every doubling of the node count
            trace.append((tr.n, clock() - t0, float(tr.u[0])))
            if log:
                log(f"upper search: {tr.n} nodes, {trace[-1][1]:.1f} s, upper {tr.u[0]:.4f}")
        if tr.best[0] <= 0:
            break
    trace.append((tr.n, clock() - t0, float(tr.u[0])))
    frontier = {}  # the greedy subtree's leaves per depth: count, sum P gamma^d (U - L), sum P gamma^d
    stack = [0]
    while stack:
        n = stack.pop()
        if tr.child0[n] < 0:
            f = frontier.setdefault(int(tr.depth[n]), [0, 0.0, 0.0])
            f[0] += 1
            f[1] += float(tr.weight[n] * (tr.u[n] - tr.lo[n]))
            f[2] += float(tr.weight[n])
            continue
        a = int(np.argmax(q_values(n)[0]))
        cs = tr.child0[n] + a * Z + np.arange(Z)
        stack.extend(int(c) for c in cs if tr.prob[c] > 0)
    return SearchResult(upper=float(tr.u[0]), start=u0, lower=float(tr.lo[0]), nodes=int(tr.n), expansions=expansions,
                        refined=stats["refined"], max_depth=max_depth, seconds=clock() - t0, trace=tuple(trace),
                        crossed=stats["crossed"],
                        frontier=tuple((d, *frontier[d]) for d in sorted(frontier)))
