"""Classic scalable POMDP benchmark families, generated as flat ``POMDP``s (float64 numpy).

- ``tag()``: Tag (Pineau, Gordon & Thrun 2003): 870 states, 5 actions, 30 observations.
- ``rock_sample(n, k)``: RockSample(n, k) (Smith & Simmons 2004): ``(n*n + 1) * 2**k`` states
  (the robot's cell or "exited", times the rocks' good/bad bits), ``5 + k`` actions, 3 observations.
- ``random_sparse(S, A, Z)``: a random POMDP whose T and O rows have a fixed number of non-zeros.

``rock_sample`` and ``random_sparse`` take ``sparse=True`` for a ``SparsePOMDP`` (T as successor lists,
expected rewards), built without the dense (A, S, S) tables: what the sizes beyond a few thousand
states need.
- ``rock_sample_pomdpx(n, k)``: the same RockSample as a *factored* POMDPX (one ``<StateVar>``
  per rock plus the robot's cell), read back by ``models.pomdpx`` into the flat model.

Tests use small sizes (``rock_sample(2, 1)``, ``random_sparse(20, 3, 4)``), the benchmarks the
classic ones (Tag, RockSample(4,4), (5,7), (7,8)).
"""

from __future__ import annotations

import numpy as np

from .pomdp import POMDP, SparsePOMDP

__all__ = ["tag", "TAG_CELLS", "rock_sample", "rock_positions", "random_sparse", "rock_sample_pomdpx"]

# Tag's map (x, y): two full rows of 10 cells and a 3 x 3 block above cells x = 5..7
TAG_CELLS = tuple([(x, 0) for x in range(10)] + [(x, 1) for x in range(10)]
                  + [(x, y) for y in (2, 3, 4) for x in (5, 6, 7)])
_MOVES = {"north": (0, 1), "south": (0, -1), "east": (1, 0), "west": (-1, 0)}


def tag(gamma: float = 0.95) -> POMDP:
    """Tag: a robot and an opponent on the 29-cell map ``TAG_CELLS`` (870 states, as in SARSOP's file).

    States: (robot cell, opponent cell or "tagged") row-major, ``s = robot * 30 + opponent``; the
    tagged states are absorbing with reward 0. Actions: north, south, east, west (deterministic,
    blocked moves stay; reward -1) and tag (+10 on the opponent's cell, which tags it; else -10).
    The opponent, seeing the robot's cell before it moves, steps away from it: 0.4 along x (0.2 each
    way when level) and 0.4 along y (likewise), staying with 0.2 or when blocked. Observations: the
    robot's cell (29), or "same" (the opponent is on the robot's cell, or tagged). b0: uniform over
    the 841 untagged states.
    """
    cells = TAG_CELLS
    C = len(cells)
    index = {c: i for i, c in enumerate(cells)}

    def moved(i, d):
        x, y = cells[i]
        return index.get((x + d[0], y + d[1]), i)

    W = C + 1  # opponent values: cells, then tagged
    S = C * W
    actions = ("north", "south", "east", "west", "tag")
    A = len(actions)
    # opponent's next-cell distribution given (robot cell r, opponent cell o)
    opp = np.zeros((C, C, C))
    for r in range(C):
        rx, ry = cells[r]
        for o in range(C):
            ox, oy = cells[o]
            opp[r, o, o] += 0.2
            for axis_d, diff in (((1, 0), ox - rx), ((0, 1), oy - ry)):
                away = [axis_d] if diff > 0 else [(-axis_d[0], -axis_d[1])] if diff < 0 else \
                    [axis_d, (-axis_d[0], -axis_d[1])]
                for d in away:
                    opp[r, o, moved(o, d)] += 0.4 / len(away)
    T = np.zeros((A, S, S))
    R = np.zeros((A, S, S))
    for a, name in enumerate(actions):
        for r in range(C):
            nr = moved(r, _MOVES[name]) if name in _MOVES else r
            T[a, r * W + C, r * W + C] = 1.0  # tagged: absorbing, reward 0
            for o in range(C):
                s = r * W + o
                if name == "tag" and r == o:
                    T[a, s, r * W + C] = 1.0
                    R[a, s, :] = 10.0
                    continue
                T[a, s, nr * W: nr * W + C] = opp[r, o]
                R[a, s, :] = -1.0 if name in _MOVES else -10.0
    Z = C + 1
    O = np.zeros((A, S, Z))
    for r in range(C):
        for o in range(W):
            O[:, r * W + o, Z - 1 if o in (r, C) else r] = 1.0
    b0 = np.zeros(S)
    for r in range(C):
        b0[r * W: r * W + C] = 1.0 / (C * C)
    states = tuple(f"r{r}_" + (f"o{o}" if o < C else "tagged") for r in range(C) for o in range(W))
    observations = tuple(f"robot{r}" for r in range(C)) + ("same",)
    return POMDP(T=T, O=O, R=R, gamma=np.float64(gamma), b0=b0, states=states, actions=actions,
                 observations=observations, name="tag")


_RS78 = ((2, 0), (0, 1), (3, 1), (6, 3), (2, 4), (3, 4), (5, 5), (1, 6))


def rock_positions(n: int, k: int, seed: int = 0) -> tuple[tuple[int, int], ...]:
    """Rock cells of RockSample(n, k): the usual ones for (7, 8), else k distinct cells drawn with ``seed``."""
    if n < 1 or not 0 <= k <= n * n:
        raise ValueError(f"rock_positions: n={n}, k={k} (expected n >= 1 and 0 <= k <= n*n)")
    if (n, k) == (7, 8):
        return _RS78
    rng = np.random.default_rng(seed)
    flat = rng.choice(n * n, size=k, replace=False)
    return tuple((int(i % n), int(i // n)) for i in flat)


def _rock_tables(n, k, rocks, d0):
    """Per-variable tables of RockSample: robot moves (A, P, P'), rock flips on sample, check accuracy."""
    P = n * n + 1  # cells (x + n*y) and "exited"
    exited = P - 1
    A = 5 + k
    move = np.zeros((A, P), np.int64)  # next robot cell
    reward = np.zeros((A, P, 2 ** k))  # reward of (action, cell, rocks)
    for a in range(A):
        for p in range(P):
            move[a, p] = p
            if p == exited or a >= 4:
                continue
            x, y = p % n, p // n
            dx, dy = list(_MOVES.values())[a]
            nx, ny = x + dx, y + dy
            if nx >= n:
                move[a, p] = exited
                reward[a, p, :] = 10.0
            elif 0 <= nx and 0 <= ny < n:
                move[a, p] = nx + n * ny
    bits = (np.arange(2 ** k)[:, None] >> (k - 1 - np.arange(k))[None, :]) & 1  # rock i is bit i (rock 0 first)
    rock_at = {x + n * y: i for i, (x, y) in enumerate(rocks)}
    for p in range(n * n):
        if p in rock_at:
            i = rock_at[p]
            reward[4, p, :] = np.where(bits[:, i] == 1, 10.0, -10.0)
        else:
            reward[4, p, :] = -100.0
    acc = np.full((k, P), 0.5)
    for i, (rx, ry) in enumerate(rocks):
        for p in range(n * n):
            d = np.hypot(p % n - rx, p // n - ry)
            acc[i, p] = 0.5 + 0.5 * 2.0 ** (-d / d0)
    return P, A, move, reward, bits, rock_at, acc


def rock_sample(n: int = 4, k: int = 4, seed: int = 0, rocks=None, half_efficiency: float | None = None,
                gamma: float = 0.95, sparse: bool = False) -> POMDP | SparsePOMDP:
    """RockSample(n, k): a rover on an n x n grid with k rocks of unknown quality.

    State index ``cell * 2**k + rocks`` (cell ``x + n*y``, then "exited" = n*n; rock 0 the most
    significant bit, 1 = good). Actions: north, south, east, west (blocked moves stay; east from the
    last column exits: +10, absorbing), sample (+10 on a good rock, which turns bad; -10 on a bad
    one; -100 off any rock), check_i (observe rock i: right with probability
    0.5 + 0.5 * 2**(-d / half_efficiency), d the Euclidean distance; default half_efficiency n).
    Observations: none, good, bad. b0: the robot at (0, n // 2), rocks independently good with 0.5.
    rocks: cells (x, y) (default ``rock_positions(n, k, seed)``). sparse: a ``SparsePOMDP`` (successor
    lists, expected rewards; what RockSample(5,7) and (7,8) need: their dense T would take 1.3 / 16 GB),
    else the dense ``POMDP`` (its ``to_dense()``).
    """
    rocks = tuple(rock_positions(n, k, seed) if rocks is None else tuple(map(tuple, rocks)))
    if len(rocks) != k or len(set(rocks)) != k or any(not (0 <= x < n and 0 <= y < n) for x, y in rocks):
        raise ValueError(f"rock_sample: rocks={rocks} (expected {k} distinct cells of the {n} x {n} grid)")
    d0 = float(half_efficiency or n)
    P, A, move, reward, bits, rock_at, acc = _rock_tables(n, k, rocks, d0)
    K = 2 ** k
    S = P * K
    p_of, m_of = np.divmod(np.arange(S), K)
    succ = np.empty((A, S, 1), np.int32)  # deterministic moves: one successor per row
    for a in range(A):
        nm = m_of.copy()
        if a == 4:  # sampling a good rock turns it bad
            for cell, i in rock_at.items():
                hit = (p_of == cell) & (bits[m_of, i] == 1)
                nm[hit] = m_of[hit] & ~(1 << (k - 1 - i))
        succ[a, :, 0] = move[a, p_of] * K + nm
    r = reward[:, p_of, m_of]  # (A, S)
    O = np.zeros((A, S, 3))
    O[:, :, 0] = 1.0
    for i in range(k):
        q = acc[i, p_of]
        good = bits[m_of, i] == 1
        O[5 + i] = np.stack([np.zeros(S), np.where(good, q, 1 - q), np.where(good, 1 - q, q)], axis=-1)
    b0 = np.zeros(S)
    b0[(n // 2) * n * K: (n // 2) * n * K + K] = 1.0 / K  # cell (0, n // 2)
    cell_names = [f"x{p % n}y{p // n}" for p in range(n * n)] + ["exit"]
    states = tuple(f"{c}_" + "".join("G" if b else "B" for b in bits[m]) if k else c
                   for c in cell_names for m in range(K))
    actions = ("north", "south", "east", "west", "sample") + tuple(f"check{i}" for i in range(k))
    model = SparsePOMDP(succ_idx=succ, succ_val=np.ones((A, S, 1)), O=O, r=r, gamma=np.float64(gamma), b0=b0,
                        states=states, actions=actions, observations=("none", "good", "bad"),
                        name=f"rocksample_{n}_{k}")
    return model if sparse else model.to_dense()


def random_sparse(n_states: int, n_actions: int, n_obs: int, nnz_t: int = 4, nnz_o: int = 2, seed: int = 0,
                  gamma: float = 0.95, sparse: bool = False) -> POMDP | SparsePOMDP:
    """A random POMDP: every T row has ``nnz_t`` successors and every O row ``nnz_o`` observations, with
    Dirichlet(1) probabilities; rewards r[a, s] uniform in [-1, 1] (on every s'); b0 uniform.
    sparse: the ``SparsePOMDP`` (T as its successor lists), else the dense ``POMDP``; same numbers."""
    S, A, Z = int(n_states), int(n_actions), int(n_obs)
    if S < 1 or A < 1 or Z < 1 or not (1 <= nnz_t <= S and 1 <= nnz_o <= Z):
        raise ValueError(f"random_sparse: S={S}, A={A}, Z={Z}, nnz_t={nnz_t}, nnz_o={nnz_o} "
                         "(expected positive sizes, 1 <= nnz_t <= S, 1 <= nnz_o <= Z)")
    rng = np.random.default_rng(seed)

    def rows(n_rows, width, nnz):  # column indices and probabilities of each row's non-zeros
        return np.argsort(rng.random((n_rows, width)), axis=1)[:, :nnz], rng.dirichlet(np.ones(nnz), size=n_rows)

    def dense(idx, val, width):
        out = np.zeros((idx.shape[0], width))
        np.put_along_axis(out, idx, val, axis=1)
        return out

    t_idx, t_val = rows(A * S, S, nnz_t)
    O = dense(*rows(A * S, Z, nnz_o), Z).reshape(A, S, Z)
    r = rng.uniform(-1.0, 1.0, size=(A, S))
    names = dict(states=tuple(f"s{i}" for i in range(S)), actions=tuple(f"a{i}" for i in range(A)),
                 observations=tuple(f"o{i}" for i in range(Z)), name=f"random_{S}_{A}_{Z}")
    if sparse:
        return SparsePOMDP(succ_idx=t_idx.reshape(A, S, nnz_t).astype(np.int32), succ_val=t_val.reshape(A, S, nnz_t),
                           O=O, r=r, gamma=np.float64(gamma), b0=np.full(S, 1.0 / S), **names)
    R = np.broadcast_to(r[:, :, None], (A, S, S)).copy()
    return POMDP(T=dense(t_idx, t_val, S).reshape(A, S, S), O=O, R=R, gamma=np.float64(gamma),
                 b0=np.full(S, 1.0 / S), **names)


def rock_sample_pomdpx(n: int = 2, k: int = 1, seed: int = 0, rocks=None, half_efficiency: float | None = None,
                       gamma: float = 0.95, path=None) -> str:
    """RockSample(n, k) as a factored POMDPX: ``<StateVar>`` robot (cells then "exit", ``fullyObs``) and one
    per rock (good/bad), CPTs per variable, rewards as ``<Func>``s over (action, robot[, rock]). Read with
    ``models.pomdpx.read_pomdpx`` it gives ``rock_sample(n, k, ...)`` (same state order, numbers, names of
    actions and observations). Written to ``path`` if given; returns the text."""
    rocks = tuple(rock_positions(n, k, seed) if rocks is None else tuple(map(tuple, rocks)))
    d0 = float(half_efficiency or n)
    P, A, move, reward, bits, rock_at, acc = _rock_tables(n, k, rocks, d0)
    cells = [f"x{p % n}y{p // n}" for p in range(n * n)] + ["exit"]
    actions = ["north", "south", "east", "west", "sample"] + [f"check{i}" for i in range(k)]

    def num(x):
        return repr(float(x))

    out = ["<?xml version='1.0' encoding='UTF-8'?>",
           "<pomdpx version='0.1' id='rocksample'>",
           f"<Description>RockSample({n},{k}) factored (fabric_jax.models.generators)</Description>",
           f"<Discount>{num(gamma)}</Discount>", "<Variable>",
           '<StateVar vnamePrev="robot_0" vnameCurr="robot_1" fullyObs="true">',
           "<ValueEnum>" + " ".join(cells) + "</ValueEnum>", "</StateVar>"]
    for i in range(k):
        out += [f'<StateVar vnamePrev="rock{i}_0" vnameCurr="rock{i}_1">', "<ValueEnum>bad good</ValueEnum>",
                "</StateVar>"]
    out += ['<ObsVar vname="obs_sensor">', "<ValueEnum>none good bad</ValueEnum>", "</ObsVar>",
            '<ActionVar vname="action_robot">', "<ValueEnum>" + " ".join(actions) + "</ValueEnum>", "</ActionVar>",
            '<RewardVar vname="reward_move"/>', '<RewardVar vname="reward_sample"/>']
    # one <RewardVar> per <Func>: SARSOP's parser refuses a model with more functions than reward variables
    out += [f'<RewardVar vname="reward_rock{i}"/>' for i in range(k)]
    out += ["</Variable>",
            "<InitialStateBelief>", "<CondProb>", "<Var>robot_0</Var>", "<Parent>null</Parent>",
            '<Parameter type="TBL">', "<Entry>", "<Instance>-</Instance>",
            "<ProbTable>" + " ".join("1.0" if p == (n // 2) * n else "0.0" for p in range(P)) + "</ProbTable>",
            "</Entry>", "</Parameter>", "</CondProb>"]
    for i in range(k):
        out += ["<CondProb>", f"<Var>rock{i}_0</Var>", "<Parent>null</Parent>", '<Parameter type="TBL">',
                "<Entry>", "<Instance>-</Instance>", "<ProbTable>uniform</ProbTable>", "</Entry>",
                "</Parameter>", "</CondProb>"]
    out += ["</InitialStateBelief>", "<StateTransitionFunction>", "<CondProb>", "<Var>robot_1</Var>",
            "<Parent>action_robot robot_0</Parent>", '<Parameter type="TBL">']
    for a in range(A):
        for p in range(P):
            out += ["<Entry>", f"<Instance>{actions[a]} {cells[p]} {cells[move[a, p]]}</Instance>",
                    "<ProbTable>1.0</ProbTable>", "</Entry>"]
    out += ["</Parameter>", "</CondProb>"]
    for i in range(k):
        out += ["<CondProb>", f"<Var>rock{i}_1</Var>", f"<Parent>action_robot robot_0 rock{i}_0</Parent>",
                '<Parameter type="TBL">', "<Entry>", f"<Instance>* * - -</Instance>",
                "<ProbTable>identity</ProbTable>", "</Entry>"]
        rx, ry = rocks[i]
        out += ["<Entry>", f"<Instance>sample {cells[rx + n * ry]} good -</Instance>",
                "<ProbTable>1.0 0.0</ProbTable>", "</Entry>", "</Parameter>", "</CondProb>"]
    out += ["</StateTransitionFunction>", "<ObsFunction>", "<CondProb>", "<Var>obs_sensor</Var>",
            "<Parent>action_robot robot_1 " + " ".join(f"rock{i}_1" for i in range(k)) + "</Parent>",
            '<Parameter type="TBL">', "<Entry>", "<Instance>* * " + "* " * k + "-</Instance>",
            "<ProbTable>1.0 0.0 0.0</ProbTable>", "</Entry>"]
    for i in range(k):
        for p in range(P):
            q = acc[i, p]
            for good, row in ((1, (0.0, q, 1 - q)), (0, (0.0, 1 - q, q))):
                rk = ["*"] * k
                rk[i] = "good" if good else "bad"
                out += ["<Entry>", f"<Instance>check{i} {cells[p]} {' '.join(rk)} -</Instance>",
                        "<ProbTable>" + " ".join(num(v) for v in row) + "</ProbTable>", "</Entry>"]
    out += ["</Parameter>", "</CondProb>", "</ObsFunction>", "<RewardFunction>",
            "<Func>", "<Var>reward_move</Var>", "<Parent>action_robot robot_0</Parent>", '<Parameter type="TBL">']
    for a in range(A):
        for p in range(P):
            if a != 4 and reward[a, p, 0] != 0:
                out += ["<Entry>", f"<Instance>{actions[a]} {cells[p]}</Instance>",
                        f"<ValueTable>{num(reward[a, p, 0])}</ValueTable>", "</Entry>"]
    out += ["</Parameter>", "</Func>"]
    # sampling: -100 off the rocks (one Func over (action, robot)), +-10 on rock i (one Func per rock)
    out += ["<Func>", "<Var>reward_sample</Var>", "<Parent>action_robot robot_0</Parent>", '<Parameter type="TBL">']
    for p in range(n * n):
        if p not in rock_at:
            out += ["<Entry>", f"<Instance>sample {cells[p]}</Instance>", "<ValueTable>-100.0</ValueTable>",
                    "</Entry>"]
    out += ["</Parameter>", "</Func>"]
    for i in range(k):
        rx, ry = rocks[i]
        out += ["<Func>", f"<Var>reward_rock{i}</Var>", f"<Parent>action_robot robot_0 rock{i}_0</Parent>",
                '<Parameter type="TBL">', "<Entry>", f"<Instance>sample {cells[rx + n * ry]} -</Instance>",
                "<ValueTable>-10.0 10.0</ValueTable>", "</Entry>", "</Parameter>", "</Func>"]
    out += ["</RewardFunction>", "</pomdpx>", ""]
    text = "\n".join(out)
    if path is not None:
        from pathlib import Path

        Path(path).write_text(text)
    return text
