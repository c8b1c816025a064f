"""Batched point-based POMDP solver with a lower and an upper bound, in JAX.

One solve keeps, per model, a fixed-capacity belief set ``B`` (slot 0 is ``b0``)
that grows by reachable-belief expansion, and iterates:

1. **Lower bound** — a full point-based (PBVI) backup at every belief of ``B`` in
   parallel. The alpha set is one vector per belief slot plus the ``A`` blind-policy
   vectors ("always do a", exact values, so valid lower bounds). A belief keeps its
   previous vector when the backup is not better there (Perseus' rule), so the
   value at every belief of ``B`` never decreases. Each vector remembers its action
   and, per observation, the vector it continues with: a policy graph. ``sweeps``
   cheap Jacobi sweeps then evaluate that graph (alpha_k <- r_a + gamma sum_z
   P_a,z alpha_succ(k,z), O(K Z S^2) each instead of the backup's O(B A Z K S)),
   kept where better at the vector's own belief (point-based policy iteration).
   Every vector is the value of a conditional plan, so ``max_k alpha_k . b`` is a
   lower bound everywhere. With gamma near 1 (the A-POMDP: 0.98) this is what
   makes the lower bound converge in tens of iterations instead of hundreds.
2. **Upper bound** — the fast informed bound (FIB, an upper bound tighter than
   QMDP, iterated from ``max r / (1 - gamma)`` downwards so every iterate is an
   upper bound) and, with ``upper="sawtooth"``, point upper values at the beliefs
   of ``B`` improved by Bellman backups through a sawtooth interpolation
   (Hauskrecht 2000): at a successor belief t, anchor j with ratio
   rho = min_s t(s) / b_j(s) gives V(t) <= rho ub_j + U(t - rho b_j), with U the
   corner values (classic sawtooth) or FIB (tighter where the remainder is
   interior); the best anchor per successor is chosen in the full backup, then
   ``sweeps`` cheap sweeps reuse those anchors with the improving point values.
   For small models (``grid``, "auto": at most 2,048 grid points, i.e. S <= 63) a fixed
   Freudenthal grid of upper values (``fabric_jax.solvers.upper_bound``, Lovejoy 1991) is
   backed up as well and read wherever FIB is (min with it): its interpolation passes an
   improvement on in full where the sawtooth's ratio passes only a fraction, so on the
   A-POMDPs it is what lowers the upper bound (user study: 161.5 FIB -> ~153.6). With ``upper_delay`` 2
   (``fabric-solve``'s default for small dense models) FIB is read min the two-step delayed-state bound
   (``fabric_jax.solvers.delayed_bound``: the relaxation that tells the state two steps late; user study at
   b0 161.5 -> 147.8, with the grid and 60 CPU s 147.5); 3 and 4 also read the three- and four-step bounds at b0
   and the corners (142.72, 140.70), and ``upper_lookahead`` backs that bound up over the full tree below b0
   (user study, 4 and two levels: 140.66). ``upper_search`` then searches the exact belief tree below b0
   best-first after the solve (``fabric_jax.solvers.tree_upper``, host numpy; its leaves read those tables) and
   reports min(the solve's upper bound, the search's root): user study, four steps, 4e5 nodes: 140.542.
3. **Expansion** — ``n_walkers`` belief trajectories from ``b0`` take actions greedy
   on the upper bound (one-step lookahead, like HSVI), greedy on the lower bound,
   or random, sample observations from ``P(z | b, a)``, and add each new belief to
   a free slot of ``B`` when its L1 distance to every belief of ``B`` exceeds
   ``min_dist``. Walkers restart from ``b0`` after ``horizon`` steps.

With ``expansion="trials"`` (opt-in; ``fabric-solve --expansion trials``) an iteration is instead an
HSVI/SARSOP-style deep search (``_trial_step``): ``n_trials`` trials side by side descend from ``b0``, action
greedy on the upper bound, observation by weighted excess gap, until the gap is below a target growing as
gamma^-t; their beliefs join the set, and both bounds are backed up only at the beliefs on the paths, deepest
level first (one ``lax.cond``-guarded backup per level, a ``fori_loop`` up the paths), then the sweeps. An
iteration's cost is then set by the trials' depth, not by the belief set's size (only the sweeps and the sawtooth's
anchors grow with it). RockSample(5,7), 10 CPU s, 256 beliefs: lower 25.3-26.2 over seeds 0-3 and reruns
(walkers, 64 beliefs: 22.5; SARSOP 25.66); 100 CPU s: 26.25 (SARSOP 26.25). Tag 10 s: -6.35 to -6.52 (SARSOP
-6.22), 100 s: -6.12 (SARSOP -6.21). Opt-in: on the user-study A-POMDP at 10 s its upper bound was 0.2 looser.

The loop stops when the gap at ``b0`` is within ``atol + tol * max(|lower|, |upper|)``,
when neither bound at ``b0`` moved by more than ``stall_tol`` (relative) for
``stall_iter`` iterations, or after ``max_iter`` iterations; ``Policy.converged`` says
whether the gap was reached, ``Policy.iterations`` how many iterations ran. A walker
restarts at ``b0`` early where the bounds at its belief already agree (HSVI's trial end).

Kernels (pure, jit/vmap-able, one model; a batch is a ``map_fn`` over them)::

    inp = solver_inputs(model, config)        # host arrays; sparse T lists where T is sparse
    tb = prepare(inp, config)                 # Tables: rewards, blind lower bounds, FIB
    st = init(tb, key, config)                # PBVIState (named fields, see its docstring)
    st = step(tb, st, config)                 # one iteration; run() loops it in a while_loop
    pol = finish(tb, st, config)              # Policy

``solve_kernel`` chains them; ``batch_solver(config, map_fn)`` jits it under ``jax.vmap`` (or
any map, e.g. the device-sharded map of ``fabric_jax.scale.sharding``); ``solve_pomdp_batch``
is that with validation. ``solve_anytime`` runs ``run`` in chunks until a deadline (the limit
counts the whole call: compiles, initial bounds, iterations and ``finish``) with no stall stop:
when the belief set is full and the time left allows a compile, ``grow_state`` doubles its
capacity (compiled in a thread beside the iterations) and the solve continues from its state.

Memory: ``plan_memory`` sizes the chunks (lower backup: beliefs; sawtooth: successor beliefs;
dense sweeps: vectors) so the estimated peak stays under ``config.memory_limit`` (default half
the device's memory), and raises ``MemoryLimitError`` (with the terms of the estimate) before
anything compiles when even chunks of one do not fit. Successor beliefs are formed per chunk
(``tau = O_z * (b T_a)``), never the (A, S, S', Z) tensor; a sparse T (at most S/4 non-zeros
per row and column) is kept as successor/predecessor lists; sawtooth anchors of large models
keep their 64 largest entries (``anchor_support``; an anchor with a wider support is skipped,
which keeps the bound valid). The estimate covers the whole compiled solve (prepare, the while-loop
of steps with its carried state, finish), checked against XLA's memory analysis of the compiled
program (within 2.5x above it on the tested shapes); the solver's programs compile without the CPU's
library (YNNPACK) fusions (``solver_jit``), which materialised the sparse gathers, and on the CPU the
chunks the config leaves open are capped at a cache-sized working set (faster too): RockSample(7,8),
64 beliefs: the loop held 1,396 MiB (estimate 526) before, 103 MiB (estimate 108) now.

Cost per iteration and model: O(B·A·S·s_T + B·A·Z·K·S) for the lower backup (K = B + A, s_T
the non-zeros of a T row, S with a dense T) and, with the sawtooth, O(B·A·Z·B·k) for the
upper backup (k = S or ``anchor_support``); the corner backups (``corners``, on for S <= 256)
add O(S·A·Z·B·k). Sweeps cost O(K·Z·S + K·S·s_T) (lower) and O(B·A·Z) (upper) each.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax.models.pomdp import POMDP, ModelError, Problem, SparsePOMDP, check
from fabric_jax.solvers.policy import Policy
from fabric_jax.solvers import delayed_bound as udelay
from fabric_jax.solvers import tree_upper
from fabric_jax.solvers import upper_bound as ugrid

__all__ = ["PBVIConfig", "PBVIState", "SolverInputs", "Tables", "MemoryPlan", "MemoryLimitError",
           "solver_inputs", "prepare", "init", "step", "run", "is_finished", "finish", "solve_kernel",
           "batch_solver", "solver_jit", "exact_matmuls", "SOLVER_MATMUL_PRECISION", "check_solvable", "check_batch", "plan_memory", "plan_inputs", "default_memory_limit", "grow_state",
           "AnytimeInfo", "solve_anytime", "search_bound", "solve_searched", "solve_pomdp", "solve_pomdp_batch", "fib_bound", "blind_alphas"]

_NEG = -1e30


@dataclasses.dataclass(frozen=True)
class PBVIConfig:
    """Solver settings (hashable: static under ``jit``; each distinct config compiles once).

    n_beliefs: belief-set capacity (slot 0 is b0).
    n_alphas: alpha capacity of the returned policy; None keeps every distinct vector
        (n_beliefs + A slots). Smaller: the vectors maximal at most beliefs are kept
        (always the one maximal at b0).
    max_iter: iterations (one lower backup, one upper backup, one expansion step each).
    tol, atol: stop when upper - lower <= atol + tol * max(|lower|, |upper|) at b0.
    upper: "sawtooth" (FIB + point-set sawtooth updates) or "fib" (FIB only; cheaper).
    corners: with the sawtooth, also back up the corner (one-state) upper values; costs
        O(S·A·Z·B·S) per iteration; "auto": when S <= 256.
    n_walkers, horizon: expansion trajectories and their length before restarting at b0.
    explore: probability of a random action in expansion; ub_greedy: probability of the
        upper-bound-greedy action (else lower-bound-greedy).
    obs_sampling: "prob" (walkers draw z from P(z | b, a)) or "gap" (from P(z | b, a) times
        the bound gap at the successor, plus a small share of P(z | b, a): SARSOP/HSVI-style
        sampling toward the beliefs where the bounds disagree).
    min_dist: L1 distance under which a new belief counts as already in the set.
    backup_beliefs: beliefs backed up per iteration (both bounds); None: every belief of the set. A number:
        b0, the walkers' current beliefs (their slot, or the nearest one where not added) and random filled
        slots up to that many (HSVI/SARSOP-style local backups: an iteration then costs about the same at any
        set size, and the policy-graph sweeps, which stay over the whole set, carry the improvements).
    chunk: beliefs per lower-backup chunk; upper_chunk: successor beliefs per sawtooth
        chunk; sweep_chunk: vectors per dense policy-graph sweep chunk. None: chosen by
        ``plan_memory`` from ``memory_limit``.
    memory_limit: bytes the solve may use (per call, all models of a batch together); None:
        ``default_memory_limit()`` (half the device's memory). A solve that cannot fit raises
        ``MemoryLimitError`` before any compilation.
    sparse: "auto" (sparse successor/predecessor lists for T when its rows have at most S/4
        non-zeros), True or False.
    anchor_support: sawtooth anchors as their ``anchor_support`` largest entries (an anchor with a
        larger support is skipped: still a valid bound, just not used), so a ratio costs
        O(anchor_support) instead of O(S); None: every entry (O(S)); "auto": None when S <= 256,
        else 256 with ``expansion="trials"`` (its backups cover a few beliefs a level; RockSample(5,7)'s beliefs
        have up to 2^7 non-zeros, and 64 left most anchors out: upper 30.49 vs 30.03, lower 25.39 vs 26.17 after 15
        iterations), else 64.
    sweeps: policy-graph evaluation sweeps per iteration, for both bounds (0: plain PBVI).
    stall_iter, stall_tol: stop (unconverged) when neither bound at b0 moved by more than
        stall_tol * max(1, |bound|) for stall_iter iterations (not under ``solve_anytime``).
    fib_iter, fib_tol: FIB iteration cap and relative residual tolerance.
    grid: with the sawtooth, the resolution M of a fixed Freudenthal grid of upper values
        (``fabric_jax.solvers.upper_bound``: every belief with entries in multiples of 1/M), backed up
        up to ``grid_sweeps`` times per iteration (fewer once no value falls by ``grid_tol`` relative) and
        used wherever the upper bound is read (min with the sawtooth); 0: off; "auto": the largest
        M >= 2 with at most ``grid_points`` points (off when none: S > 63 at the default 2048).
    expansion: how an iteration chooses where to back up. "walkers": the whole set (or ``backup_beliefs``
        slots) is backed up, then ``n_walkers`` walkers take one step each (above). "trials": HSVI/SARSOP-style
        deep search (``_trial_step``): ``n_trials`` trials side by side descend from b0 up to ``trial_depth``
        steps, action greedy on the upper bound, observation by weighted excess gap
        P(z | b, a) (gap(b_az) - eps gamma^-(t+1)) (trial 0 its argmax, the others sampled in proportion to the
        positive excess), eps = ``trial_gap`` times the gap at b0; a trial ends where no observation's excess is
        positive. Its beliefs join the set, then both bounds are backed up at the beliefs on the paths only,
        deepest first, so a value found at the end of a path reaches b0 in one iteration.
    upper_delay: where FIB is read as an upper bound, 2 also reads the two-step delayed-state bound
        (``fabric_jax.solvers.delayed_bound``: the state told two steps late instead of one; tighter, min with
        FIB; a table of S (A Z)^2 values computed once by ``prepare``; dense models only); 1: FIB alone;
        "auto": 2 where one sweep of the table costs at most ``delayed_bound.DELAYED_WORK`` (user study: FIB
        161.52 -> 147.80 at b0), else 1; 3: also the three-step bound at b0 and the corners (a table of
        S (A Z)^3 values: user study 4.1e6, 142.72 at b0); 4: also the four-step one there (S (A Z)^4 values:
        user study 2.9e8, 1.15 GB float32, its build holds up to four such tables, ``delayed_bound.delayed_bytes``,
        counted by ``plan_memory``, which refuses it where it does not fit ``memory_limit``; 140.696 at b0 after 26
        sweeps, about 300 CPU s on the 2-core VM).
    delay_tol: relative residual at which the four-step table's iteration stops (the two- and three-step tables
        use ``fib_tol``): every iterate is an upper bound, so a looser tol only loosens the bound a little (user
        study at 1e-5: 26 sweeps; the three-step table at 1e-5 ends 0.026 above its limit).
    upper_lookahead: the upper value at b0 starts as the informed bound (FIB min the delayed-state bounds read at
        b0) backed up this many times over the full tree below b0 (``_lookahead_upper``; (A Z)^d reads of the
        bound, once, in ``init``); 0: the informed bound itself. Where b0 is a corner its corner value starts there
        too. User study with ``upper_delay`` 4: 140.696 (d = 0; d = 1 gains nothing there, b0 knows its state),
        140.659 (d = 2, about 100 CPU s); with the three-step bound (tables to 1e-5): 142.749, 142.748, 142.667.
    upper_search: after the solve, a best-first search of the exact belief tree below b0 with this many nodes at
        most (``tree_upper.search_upper``, host numpy: leaves read FIB and the ``upper_delay`` tables, the
        largest one's full read only at the upper-greedy action's children; backed up U, L from the solve's
        vectors): the reported upper bound is min(the solve's, the search's root), both valid; 0: off (the
        default: the solve is unchanged). User study with ``upper_delay`` 4: 140.696 -> 140.607 at 1.8e4 nodes
        (70 CPU s), 140.565 at 1.4e5 (566 s), 140.542 at 4e5 (1,454 s): with the 2,400 CPU s solve's lower bound
        139.168, a certified gap of 0.987 %. Host memory about 0.3 KB a node besides the tables. Needs a dense T.
        Not counted in ``solve_anytime``'s limit.
    upper_search_time: the search's time cap in seconds (of the solve's clock; None: the node budget alone).
    upper_obs: with ``expansion="trials"``, observations per (belief, action) whose successors' upper bound is the
        sawtooth (the most likely ones; FIB at the others: valid, looser where the skipped ones are possible);
        "auto": twice the observations possible after one step from b0 and one action (90th percentile,
        ``_successor_support``; Tag: 4 of 30), all without a plan; b0 itself always reads all.
    """

    n_beliefs: int = 256
    n_alphas: int | None = None
    max_iter: int = 300
    tol: float = 1e-3
    atol: float = 1e-6
    upper: str = "sawtooth"
    corners: Any = "auto"
    n_walkers: int = 16
    horizon: int = 60
    explore: float = 0.1
    ub_greedy: float = 0.5
    obs_sampling: str = "prob"
    min_dist: float = 1e-3
    backup_beliefs: int | None = None
    chunk: int | None = None
    upper_chunk: int | None = None
    sweep_chunk: int | None = None
    memory_limit: float | None = None
    sparse: Any = "auto"
    anchor_support: Any = "auto"
    sweeps: int = 30
    stall_iter: int = 25
    stall_tol: float = 1e-4
    fib_iter: int = 5000
    fib_tol: float = 1e-7
    grid: Any = "auto"
    grid_points: int = 2048
    grid_sweeps: int = 30
    grid_tol: float = 1e-6
    expansion: str = "walkers"
    n_trials: int = 2
    upper_obs: Any = "auto"
    trial_depth: int = 60
    trial_gap: float = 0.1
    upper_delay: Any = 1
    delay_tol: float = 1e-5
    upper_lookahead: int = 0
    upper_search: int = 0
    upper_search_time: float | None = None

    def __post_init__(self):
        errs = []
        if self.n_beliefs < 1:
            errs.append(f"n_beliefs={self.n_beliefs} (expected >= 1)")
        if self.n_alphas is not None and self.n_alphas < 1:
            errs.append(f"n_alphas={self.n_alphas} (expected >= 1 or None)")
        if self.max_iter < 0:
            errs.append(f"max_iter={self.max_iter} (expected >= 0)")
        if self.upper not in ("sawtooth", "fib"):
            errs.append(f"upper={self.upper!r} (expected 'sawtooth' or 'fib')")
        if self.obs_sampling not in ("prob", "gap"):
            errs.append(f"obs_sampling={self.obs_sampling!r} (expected 'prob' or 'gap')")
        if not (0.0 <= self.explore <= 1.0 and 0.0 <= self.ub_greedy <= 1.0 and self.explore + self.ub_greedy <= 1.0):
            errs.append(f"explore={self.explore}, ub_greedy={self.ub_greedy} (expected probabilities summing to <= 1)")
        if self.n_walkers < 1 or self.horizon < 1:
            errs.append(f"n_walkers={self.n_walkers}, horizon={self.horizon} (expected >= 1)")
        for f in ("chunk", "upper_chunk", "sweep_chunk", "backup_beliefs"):
            v = getattr(self, f)
            if v is not None and v < 1:
                errs.append(f"{f}={v} (expected >= 1 or None)")
        if self.memory_limit is not None and not self.memory_limit > 0:
            errs.append(f"memory_limit={self.memory_limit} (expected a positive number of bytes or None)")
        if self.corners not in ("auto", True, False):
            errs.append(f"corners={self.corners!r} (expected 'auto', True or False)")
        if self.anchor_support not in ("auto", None) and not (isinstance(self.anchor_support, int)
                                                              and self.anchor_support >= 1):
            errs.append(f"anchor_support={self.anchor_support} (expected >= 1 or None)")
        if self.sparse not in ("auto", True, False):
            errs.append(f"sparse={self.sparse!r} (expected 'auto', True or False)")
        if self.stall_iter < 1 or self.stall_tol < 0:
            errs.append(f"stall_iter={self.stall_iter}, stall_tol={self.stall_tol} (expected >= 1, >= 0)")
        if not (self.grid == "auto" or (isinstance(self.grid, int) and not isinstance(self.grid, bool)
                                         and (self.grid == 0 or self.grid >= 2))):
            errs.append(f"grid={self.grid!r} (expected 'auto', 0 or a resolution >= 2)")
        if self.grid_points < 1 or self.grid_sweeps < 1 or self.grid_tol < 0:
            errs.append(f"grid_points={self.grid_points}, grid_sweeps={self.grid_sweeps}, grid_tol={self.grid_tol} "
                        "(expected >= 1, >= 1, >= 0)")
        if self.expansion not in ("walkers", "trials"):
            errs.append(f"expansion={self.expansion!r} (expected 'walkers' or 'trials')")
        if not (self.upper_obs == "auto" or (isinstance(self.upper_obs, int) and self.upper_obs >= 1)):
            errs.append(f"upper_obs={self.upper_obs!r} (expected 'auto' or >= 1)")
        if self.n_trials < 1 or self.trial_depth < 1 or not self.trial_gap > 0:
            errs.append(f"n_trials={self.n_trials}, trial_depth={self.trial_depth}, trial_gap={self.trial_gap} "
                        "(expected >= 1, >= 1, > 0)")
        if self.upper_delay not in ("auto", 1, 2, 3, 4) or isinstance(self.upper_delay, bool):
            errs.append(f"upper_delay={self.upper_delay!r} (expected 'auto', 1, 2, 3 or 4)")
        if self.upper_lookahead not in (0, 1, 2, 3) or isinstance(self.upper_lookahead, bool):
            errs.append(f"upper_lookahead={self.upper_lookahead!r} (expected 0, 1, 2 or 3)")
        if (not isinstance(self.upper_search, (int, np.integer)) or isinstance(self.upper_search, bool)
                or self.upper_search < 0):
            errs.append(f"upper_search={self.upper_search!r} (expected a node budget >= 0; 0: off)")
        if self.upper_search_time is not None and (isinstance(self.upper_search_time, bool)
                                                   or not isinstance(self.upper_search_time, (int, float))
                                                   or not 0 < self.upper_search_time < float("inf")):
            errs.append(f"upper_search_time={self.upper_search_time!r} (expected a positive number of seconds or None)")
        if not self.delay_tol > 0:
            errs.append(f"delay_tol={self.delay_tol} (expected > 0)")
        if self.sweeps < 0:
            errs.append(f"sweeps={self.sweeps} (expected >= 0)")
        if self.tol < 0 or self.atol < 0:
            errs.append(f"tol={self.tol}, atol={self.atol} (expected >= 0)")
        if errs:
            raise ValueError("PBVIConfig: " + "; ".join(errs))

    def replace(self, **kw) -> "PBVIConfig":
        return dataclasses.replace(self, **kw)

    def resolved(self, n_states: int) -> "PBVIConfig":
        """The config with its "auto" choices made for a model of ``n_states`` states."""
        big = n_states > 256
        return self.replace(corners=(not big) if self.corners == "auto" else self.corners,
                            anchor_support=((256 if self.expansion == "trials" else 64) if big else None)
                            if self.anchor_support == "auto" else self.anchor_support,
                            grid=0 if self.upper != "sawtooth" else ugrid.grid_resolution(n_states, self.grid_points)
                            if self.grid == "auto" else self.grid)


# --------------------------------------------------------------------------- inputs, tables, state


class SolverInputs(NamedTuple):
    """One model's arrays as the kernels read them (a batch: the same with leading axes).

    T: (A, S, S'); O: (A, S', Z); R: (A, S, S'); gamma: (); b0: (S,).
    Sparse form of T (or all None): succ_idx, succ_val (A, S, kS) the non-zero successors
    of each row (int32 index, probability; padding has probability 0); pred_idx, pred_val
    (A, S', kP) the non-zero predecessors of each column.
    r: (A, S) expected rewards, or None (computed from T and R). Inputs of a ``SparsePOMDP``
    have r and the sparse form only (T = R = None): nothing (A, S, S) is ever held.
    obs_idx, obs_val (A, S', kO): the non-zero observations of each O row, or None (kept for models of more
    than 256 states whose rows have at most Z/4 non-zeros, e.g. Tag: one of 30; the policy-graph sweeps then
    cost O(NB S kO) instead of O(NB S Z) each); with them obs_state, obs_prob (A, Z, L): per (a, z) the
    states s' with O[a, s', z] > 0 and that probability (padding: state 0, probability 0), so the lower backup
    costs O(A Z L K) = O(A S kO K) per belief instead of O(A Z S K).
    """

    T: Any
    O: Any
    R: Any
    gamma: Any
    b0: Any
    succ_idx: Any = None
    succ_val: Any = None
    pred_idx: Any = None
    pred_val: Any = None
    r: Any = None
    obs_idx: Any = None
    obs_val: Any = None
    obs_state: Any = None
    obs_prob: Any = None

    @property
    def sparse(self) -> bool:
        return self.succ_idx is not None


class Tables(NamedTuple):
    """What every iteration reads, computed once per solve by ``prepare``.

    inp: the ``SolverInputs`` (float arrays in the solver's dtype); r: (A, S) expected
    immediate reward; Oz: (A, Z, S') O transposed; blind: (A, S) "always a" values (exact
    lower bounds); Qf: (A, S) fast informed bound (upper bound); grid: the Freudenthal grid's
    backup structure (``_GridTables``) or None; W: the two-step delayed-state bound's vectors
    (``delayed_bound.delayed_vectors``) or None (``upper_delay`` 1); W3: the three-step bound's (``upper_delay``
    >= 3; read at b0 and the corners only, a read costs O((A Z)^2 A S)) or None; W4: the four-step bound's
    (``upper_delay`` 4; read there too, O((A Z)^3 A S) a read) or None.
    """

    inp: SolverInputs
    r: Any
    Oz: Any
    blind: Any
    Qf: Any
    grid: Any = None
    W: Any = None
    W3: Any = None
    W4: Any = None


def _fib_value(tb: Tables, tau, tq=None):
    """The informed upper bound at unnormalised beliefs tau (..., S) -> (...): FIB's max_a tau . Qf_a
    (``tq`` = tau @ Qf.T where already formed), min the two-step delayed-state bound where ``tb.W`` is set."""
    return _informed(tb.Qf, tb.W, tb.inp.gamma, tau, tq)


def _start_value(tb: Tables, tau):
    """``_fib_value`` at a few beliefs (b0, the corners), min the three- and four-step bounds where ``tb.W3``,
    ``tb.W4`` are set."""
    u = _fib_value(tb, tau)
    t = tau.reshape(-1, tau.shape[-1])
    for w in (tb.W3, tb.W4):
        if w is not None:  # a read holds (rows, (A Z)^(k-1), A) values: blocks of at most 2^22 of them (CPU: cache
            # sized), 2^27 on an accelerator (the lookahead's 3.4e5 reads of the four-step bound at depth 3)
            rows = max(1, (1 << (22 if jax.default_backend() == "cpu" else 27)) // (w[-1].shape[0] * w[-1].shape[1]))
            v = _map_rows(lambda x: udelay.delayed_value(w, tb.inp.gamma, x), t, rows)
            u = jnp.minimum(u, v.reshape(tau.shape[:-1]))
    return u


def _lookahead_upper(tb: Tables, tau, depth: int):
    """The informed bound (``_start_value``: FIB min the delayed-state bounds) backed up ``depth`` times over the
    full tree below unnormalised beliefs tau (N, S) -> (N,), min the informed bound at every node: an upper
    bound (each backup of an upper bound is one), positively homogeneous. Costs (A Z)^depth reads of the bound
    per belief (user study, depth 2 at b0: 4,900 reads of the four-step bound, 1e11 multiply-adds)."""
    u = _start_value(tb, tau)
    if depth == 0:
        return u
    A, S = tb.r.shape
    Z = tb.Oz.shape[1]
    n = tau.shape[0]
    succ = (_pred(tb.inp, tau)[:, :, None, :] * tb.Oz[None]).reshape(n * A * Z, S)
    v = _lookahead_upper(tb, succ, depth - 1).reshape(n, A, Z)
    return jnp.minimum(u, jnp.max(tau @ tb.r.T + tb.inp.gamma * jnp.sum(v, axis=-1), axis=-1))


def _informed(Qf, W, gamma, tau, tq=None):
    fib = jnp.max((Qf @ tau if tau.ndim == 1 else tau @ Qf.T) if tq is None else tq, axis=-1)
    if W is None:
        return fib
    lead = tau.shape[:-1]
    return jnp.minimum(fib, udelay.delayed_value(W, gamma, tau.reshape(-1, tau.shape[-1])).reshape(lead))


class _GridTables(NamedTuple):
    """The grid's successors, fixed for a solve: for grid point g, action a, observation z, the
    Freudenthal vertices idx (G, A, Z, S) int32 and weights w (G, A, Z, S) of the unnormalised successor
    (weights sum to P(z | g, a)), its FIB value fib (G, A, Z); rg (G, A) expected rewards; corner (S,)
    int32 the grid index of each corner; init (G,) FIB at the grid points."""

    idx: Any
    w: Any
    fib: Any
    rg: Any
    corner: Any
    init: Any


_GRID_ELEMS = 1 << 18  # (rows, S, S) elements of one block of the grid tables' interpolation


def _grid_rows(S: int) -> int:
    """Successors per block of the grid tables' Freudenthal interpolation, whose pairwise order is
    O(S^2) per successor (S=60, M=2, all at once: 618 MiB by XLA's memory analysis)."""
    return int(max(1, _GRID_ELEMS // (S * S)))


def _grid_tables(inp: SolverInputs, Oz, r, Qf, M: int, W=None) -> _GridTables:
    A, S = r.shape
    P = jnp.asarray(ugrid.grid_points(S, M), r.dtype)  # (G, S)
    G, Z = P.shape[0], Oz.shape[1]
    tau = (_pred(inp, P)[:, :, None, :] * Oz[None]).reshape(G * A * Z, S)
    idx, w = _map_rows(lambda t: ugrid.interpolation(t, M), tau, _grid_rows(S))  # (rows, S, S) temporaries
    fib = _informed(Qf, W, inp.gamma, tau)
    corner = jnp.asarray(ugrid.corner_indices(S, M))
    return _GridTables(idx=idx.reshape(G, A, Z, S), w=w.reshape(G, A, Z, S), fib=fib.reshape(G, A, Z),
                       rg=P @ r.T, corner=corner, init=_informed(Qf, W, inp.gamma, P))


@chex.dataclass(frozen=True)
class PBVIState:
    """The solver's state between iterations (one model; a batch adds leading axes).

    beliefs: (NB, S) the belief set, slot 0 is b0; belief_valid: (NB,) bool used slots;
    n_filled: () int32 slots used; alphas: (NB, S) the lower-bound vector of each slot;
    actions: (NB,) int32 its action; successors: (NB, Z) int32 the vector it continues
    with per observation (index into alphas ++ blind, blind a at NB + a);
    upper_points: (NB,) upper values at the beliefs; upper_corners: (S,) upper values at the
    corners; upper_grid: (G,) upper values at the Freudenthal grid's points ((0,) without a grid);
    walkers: (NW, S) expansion beliefs; walker_steps: (NW,) int32 steps since b0; walker_slots: (NW,) int32
    the slot of each walker's last belief (where added, else the nearest slot);
    lower, upper: () bounds at b0; stall_lower, stall_upper: () the bounds when they last
    moved, at iteration stall_since (() int32); iteration: () int32; key: PRNG key.
    """

    beliefs: jax.Array
    belief_valid: jax.Array
    n_filled: jax.Array
    alphas: jax.Array
    actions: jax.Array
    successors: jax.Array
    upper_points: jax.Array
    upper_corners: jax.Array
    upper_grid: jax.Array
    walkers: jax.Array
    walker_steps: jax.Array
    walker_slots: jax.Array
    lower: jax.Array
    upper: jax.Array
    stall_lower: jax.Array
    stall_upper: jax.Array
    stall_since: jax.Array
    iteration: jax.Array
    key: jax.Array


def _nnz_lists(T: np.ndarray, k: int):
    """Indices and values of the (at most k) non-zeros of each last-axis row of T."""
    order = np.argsort(T == 0, axis=-1, kind="stable")[..., :k]  # non-zeros first, in index order
    return order.astype(np.int32), np.take_along_axis(T, order, axis=-1)


def _pred_lists(succ_idx: np.ndarray, succ_val: np.ndarray):
    """Predecessor lists (A, S', kP) of successor lists (A, S, kS) (padding: index 0, probability 0)."""
    A, S, k = succ_idx.shape
    a = np.repeat(np.arange(A), S * k)
    src = np.tile(np.repeat(np.arange(S), k), A)
    dst, val = succ_idx.reshape(-1).astype(np.int64), succ_val.reshape(-1)
    keep = val != 0
    a, src, dst, val = a[keep], src[keep], dst[keep], val[keep]
    order = np.lexsort((src, dst, a))  # by action, then target, predecessors in index order
    a, src, dst, val = a[order], src[order], dst[order], val[order]
    col = a * S + dst
    counts = np.bincount(col, minlength=A * S)
    kp = max(1, int(counts.max()) if counts.size else 1)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(col.size) - start[col]
    idx, out = np.zeros((A * S, kp), np.int32), np.zeros((A * S, kp), succ_val.dtype)
    idx[col, slot], out[col, slot] = src, val
    return idx.reshape(A, S, kp), out.reshape(A, S, kp)


def _sparse_inputs(models: SparsePOMDP, dt) -> SolverInputs:
    """Inputs of a (batch of) ``SparsePOMDP``: successor and predecessor lists, r, O; no (A, S, S) array."""
    batch = models.batch_shape
    si = np.asarray(models.succ_idx, np.int32)
    sv = np.asarray(models.succ_val, dt)
    flat_i, flat_v = si.reshape((-1,) + si.shape[-3:]), sv.reshape((-1,) + sv.shape[-3:])
    preds = [_pred_lists(i, v) for i, v in zip(flat_i, flat_v)]
    kp = max(p[0].shape[-1] for p in preds)
    pad = [(0, 0), (0, 0)]
    pi = np.stack([np.pad(i, pad + [(0, kp - i.shape[-1])]) for i, _ in preds]).reshape(batch + preds[0][0].shape[:2] + (kp,))
    pv = np.stack([np.pad(v, pad + [(0, kp - v.shape[-1])]) for _, v in preds]).reshape(batch + preds[0][0].shape[:2] + (kp,))
    return SolverInputs(T=None, O=np.asarray(models.O, dt), R=None, gamma=np.asarray(models.gamma, dt),
                        b0=np.asarray(models.b0, dt), succ_idx=si, succ_val=sv, pred_idx=pi, pred_val=pv,
                        r=np.asarray(models.r, dt))


def _obs_lists(inp: SolverInputs) -> SolverInputs:
    """``inp`` with O's non-zero lists (``SolverInputs.obs_*``) where the model has more than 256 states and O rows
    at most Z/4 non-zeros (the lower backup's and the sweeps' sums over observations; smaller models, e.g. the
    A-POMDPs, keep the dense sums)."""
    O = np.asarray(inp.O)
    S, Z = O.shape[-2:]
    k = max(1, int((O != 0).sum(-1).max()))
    if S <= 256 or 4 * k > Z:
        return inp
    idx, val = _nnz_lists(O, k)
    st, pr = _nnz_lists(np.swapaxes(O, -1, -2), max(1, int((O != 0).sum(-2).max())))  # (..., A, Z, L)
    return inp._replace(obs_idx=idx, obs_val=val, obs_state=st, obs_prob=pr)


def solver_inputs(models: POMDP | SparsePOMDP, config: PBVIConfig | None = None) -> SolverInputs:
    """Host arrays of a model (or a stacked batch) for the kernels, with T's sparse form when
    ``config.sparse`` asks for it ("auto": at most S/4 non-zeros in every row and column).
    A ``SparsePOMDP`` gives its lists (and r) only, whatever ``config.sparse`` says."""
    config = config or PBVIConfig()
    dt = jnp.result_type(float)
    if isinstance(models, SparsePOMDP):
        return _obs_lists(_sparse_inputs(models, dt))
    T = np.asarray(models.T, dt)
    base = SolverInputs(T=T, O=np.asarray(models.O, dt), R=np.asarray(models.R, dt),
                        gamma=np.asarray(models.gamma, dt), b0=np.asarray(models.b0, dt))
    base = _obs_lists(base)
    if config.sparse is False:
        return base
    S = T.shape[-1]
    nz = T != 0
    k_s = max(1, int(nz.sum(-1).max()))
    k_p = max(1, int(nz.sum(-2).max()))
    if config.sparse == "auto" and 4 * max(k_s, k_p) > S:
        return base
    si, sv = _nnz_lists(T, k_s)
    pi, pv = _nnz_lists(np.swapaxes(T, -1, -2), k_p)
    return base._replace(succ_idx=si, succ_val=sv, pred_idx=pi, pred_val=pv)


def _pred(inp: SolverInputs, bel):
    """Predicted beliefs bel @ T[a] for every action: (..., S) -> (..., A, S').

    Sparse T: a scatter-add of bel(s) T[a, s, s'] over the successor lists (A S kS terms per belief). The
    predecessor lists are padded to the largest in-degree (RockSample(5,7): 6 where the mean is 1, the exit
    state's), and their gather took 4.6 ms for 2 beliefs where the scatter takes 0.1 ms (CPU)."""
    if inp.sparse:
        A, S, kS = inp.succ_idx.shape
        lead = bel.shape[:-1]
        b = bel.reshape((-1, S))
        w = b[:, None, :, None] * inp.succ_val[None]  # (N, A, S, kS)
        a_idx = jnp.broadcast_to(jnp.arange(A)[:, None, None], (A, S, kS))
        out = jnp.zeros((b.shape[0], A, S), bel.dtype).at[:, a_idx, inp.succ_idx].add(w)
        return out.reshape(lead + (A, S))
    return jnp.einsum("...s,ast->...at", bel, inp.T)


def _back(inp: SolverInputs, v):
    """T[a] @ v[a] for every action: (..., A, S') -> (..., A, S)."""
    if inp.sparse:
        A, S, k = inp.succ_idx.shape
        vt = jnp.moveaxis(v, (-2, -1), (0, 1))  # (A, S', ...)
        g = vt[jnp.arange(A)[:, None, None], inp.succ_idx]  # (A, S, k, ...)
        val = inp.succ_val.reshape(inp.succ_val.shape + (1,) * (v.ndim - 2))
        return jnp.moveaxis(jnp.sum(g * val, axis=2), (0, 1), (-2, -1))
    return jnp.einsum("ast,...at->...as", inp.T, v)


def _map_rows(fn, xs, rows: int):
    """fn over the leading axis of the pytree xs in blocks of ``rows`` (``lax.map``; the last block
    padded by repeating row 0, the padding dropped): bounds the memory of fn's intermediates."""
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    if rows >= n:
        return fn(xs)
    nb = -(-n // rows)
    pad = nb * rows - n

    def blocks(x):
        if pad:
            x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])])
        return x.reshape((nb, rows) + x.shape[1:])

    out = jax.lax.map(fn, jax.tree_util.tree_map(blocks, xs))
    return jax.tree_util.tree_map(lambda y: y.reshape((nb * rows,) + y.shape[2:])[:n], out)


# --------------------------------------------------------------------------- bounds used for initialisation


def blind_alphas(T, r, gamma):
    """Values of the blind policies "always do a": (A, S), solving (I - gamma T_a) alpha_a = r_a."""
    S = T.shape[-1]
    eye = jnp.eye(S, dtype=T.dtype)
    return jax.vmap(lambda Ta, ra: jnp.linalg.solve(eye - gamma * Ta, ra))(T, r)


def _fib(inp: SolverInputs, r, gamma, max_iter, tol):
    q0 = jnp.full_like(r, jnp.max(r) / (1.0 - gamma))

    def body(c):
        Q, _, it = c
        OQ = inp.O[:, :, :, None] * Q.T[None, :, None, :]  # (A, S', Z, A')
        nxt = _back(inp, jnp.moveaxis(OQ, (0, 1), (-2, -1)))  # (Z, A', A, S)
        Qn = r + gamma * jnp.sum(jnp.max(nxt, axis=1), axis=0)
        Qn = jnp.minimum(Qn, Q)  # monotone from above; min keeps float noise from rising
        return Qn, jnp.max(jnp.abs(Qn - Q)), it + 1

    def cond(c):
        Q, res, it = c
        return (it < max_iter) & (res > tol * jnp.maximum(1.0, jnp.max(jnp.abs(Q))))

    return jax.lax.while_loop(cond, body, (q0, jnp.asarray(jnp.inf, r.dtype), jnp.int32(0)))


def fib_bound(T, O, r, gamma, max_iter=5000, tol=1e-7):
    """Fast informed bound Q_F (A, S), iterated from max r / (1-gamma) (an upper bound at every step).

    Q[a,s] = r[a,s] + gamma sum_z max_a' sum_s' T[a,s,s'] O[a,s',z] Q[a',s'].
    Returns (Q, iterations, residual).
    """
    return _fib(SolverInputs(T=T, O=O, R=None, gamma=gamma, b0=None), r, gamma, max_iter, tol)


def _blind_sparse(inp: SolverInputs, r, gamma, max_iter, tol):
    """Blind-policy values (A, S) by iterating alpha <- r + gamma T alpha from min_s r[a] / (1 - gamma): every
    iterate is a lower bound (a monotone operator from below), O(A S kS) each; for T held as lists only."""
    a0 = jnp.broadcast_to(jnp.min(r, axis=-1, keepdims=True) / (1.0 - gamma), r.shape)

    def body(c):
        al, _, it = c
        nxt = jnp.maximum(r + gamma * _back(inp, al), al)  # max keeps float noise from falling
        return nxt, jnp.max(jnp.abs(nxt - al)), it + 1

    def cond(c):
        al, res, it = c
        return (it < max_iter) & (res > tol * jnp.maximum(1.0, jnp.max(jnp.abs(al))))

    return jax.lax.while_loop(cond, body, (a0, jnp.asarray(jnp.inf, r.dtype), jnp.int32(0)))[0]


def prepare(inp: SolverInputs, config: PBVIConfig) -> Tables:
    """Tables of one model: expected rewards, blind-policy lower bounds, FIB upper bound."""
    dt = jnp.result_type(float)
    floats = ("T", "O", "R", "gamma", "b0", "r", "obs_val", "obs_prob") + (("succ_val", "pred_val") if inp.sparse
                                                                           else ())
    inp = inp._replace(**{f: jnp.asarray(getattr(inp, f), dt) for f in floats if getattr(inp, f) is not None})
    r = inp.r if inp.r is not None else jnp.sum(inp.T * inp.R, axis=-1)  # (A, S)
    if inp.T is None:
        blind = _blind_sparse(inp, r, inp.gamma, config.fib_iter, config.fib_tol)
    else:
        blind = blind_alphas(inp.T, r, inp.gamma)
    Qf, _, _ = _fib(inp, r, inp.gamma, config.fib_iter, config.fib_tol)
    Oz = jnp.transpose(inp.O, (0, 2, 1))
    M = config.resolved(r.shape[-1]).grid
    W = W3 = W4 = None
    delay = _upper_delay(config, inp)
    if delay >= 2:
        V2, _, _ = udelay.delayed_table(inp.T, inp.O, r, inp.gamma, Qf, config.fib_iter, config.fib_tol)
        W = udelay.delayed_vectors(inp.T, inp.O, r, inp.gamma, V2)
    if delay >= 3:
        V3, _, _ = udelay.delayed_table(inp.T, inp.O, r, inp.gamma, Qf, config.fib_iter, config.fib_tol, k=3, prev=V2)
        W3 = udelay.delayed_vectors(inp.T, inp.O, r, inp.gamma, V3)
    if delay == 4:  # each table from the one before lifted; V2, V3 and V4 are dead after their vectors
        V4, _, _ = udelay.delayed_table(inp.T, inp.O, r, inp.gamma, Qf, config.fib_iter, config.delay_tol, k=4,
                                        prev=V3)
        W4 = udelay.delayed_vectors(inp.T, inp.O, r, inp.gamma, V4)
    return Tables(inp=inp, r=r, Oz=Oz, blind=blind, Qf=Qf, grid=_grid_tables(inp, Oz, r, Qf, M, W) if M else None,
                  W=W, W3=W3, W4=W4)


def _upper_delay(config: PBVIConfig, inp: SolverInputs) -> int:
    """``config.upper_delay`` resolved for a model's inputs: 1 (FIB), 2, 3 or 4 (also the delayed-state bounds)."""
    return _delay_for(config, np.shape(inp.O)[-3:], inp.T is not None)


def _delay_for(config: PBVIConfig, shape, dense_t: bool) -> int:
    """``config.upper_delay`` resolved for a model of shape (A, S, Z), dense T or not."""
    if config.upper_delay == 1:
        return 1
    if not dense_t:
        if config.upper_delay != "auto":
            raise ValueError(f"PBVIConfig.upper_delay={config.upper_delay} needs a dense T (this model has successor "
                             "lists only)")
        return 1
    if config.upper_delay != "auto":
        return config.upper_delay
    A, S, Z = (int(x) for x in shape)
    return 2 if udelay.delayed_fits(S, A, Z) else 1


# --------------------------------------------------------------------------- the kernels (one model)


def _dims(tb: Tables, st: PBVIState | None = None, config: PBVIConfig | None = None):
    A, S = tb.r.shape
    Z = tb.Oz.shape[1]
    NB = st.beliefs.shape[0] if st is not None else config.n_beliefs
    return A, S, Z, NB


def _rows(config: PBVIConfig, n: int) -> int:
    return n if config.upper_chunk is None else config.upper_chunk


class _Anchors(NamedTuple):
    """The sawtooth's point set for one iteration: beliefs (NB, S) with their upper values."""

    B: Any
    inv: Any  # (NB, S) 1 / B where B > 0 else 0; with anchor_support k: (NB, k) at idx
    pos: Any  # (NB, S) B > 0; with anchor_support: (NB, k)
    idx: Any  # None, or (NB, k) int32 the anchor's largest entries
    valid: Any  # (NB,) usable anchors
    ub: Any  # (NB,)
    vc: Any  # (S,) corner values
    bq: Any  # (NB, A) B @ Qf.T
    coef: Any  # (NB,) ub - B @ vc on valid slots
    gv: Any = None  # (G,) grid upper values, or None
    M: int = 0  # grid resolution (static), 0 without a grid


def _anchors(tb: Tables, B, valid, ub, vc, config: PBVIConfig, gv=None) -> _Anchors:
    bq, coef = B @ tb.Qf.T, jnp.where(valid, ub - B @ vc, 0.0)
    rc = config.resolved(B.shape[-1])
    k = rc.anchor_support
    grid = (gv, rc.grid) if gv is not None and rc.grid else (None, 0)
    if k is None or k >= B.shape[-1]:
        pos = B > 0
        inv = jnp.where(pos, 1.0 / jnp.where(pos, B, 1.0), 0.0)
        return _Anchors(B, inv, pos, None, valid, ub, vc, bq, coef, *grid)
    val, idx = jax.lax.top_k(B, k)  # (NB, k)
    pos = val > 0
    inv = jnp.where(pos, 1.0 / jnp.where(pos, val, 1.0), 0.0)
    fits = jnp.sum(B > 0, axis=-1) <= k  # otherwise skipped: rho = 0 is always valid
    return _Anchors(B, inv, pos, idx.astype(jnp.int32), valid & fits, ub, vc, bq, coef, *grid)


def _saw_terms(tb: Tables, tau, an: _Anchors):
    """Sawtooth pieces at unnormalised beliefs tau (N, S).

    With anchor point j and ratio rho_j = min_s tau(s) / b_j(s), convexity gives
    V(tau) <= rho_j ub_j + U(tau - rho_j b_j) for any upper bound U of the remainder:
    the corner values (classic sawtooth) or FIB. Returns the FIB value at tau (N,), the
    corner value tau . vc (N,), FIB's action values at tau (N, A), and the best anchor
    j (N,) with its ratio (N,) (the anchor minimising the FIB-remainder bound). With a grid,
    the "FIB value" is the smaller of FIB and the grid's interpolation at tau.
    """
    tq = tau @ tb.Qf.T  # (N, A)
    fib = _fib_value(tb, tau, tq)
    if an.M:
        fib = jnp.minimum(fib, ugrid.interpolate(*ugrid.interpolation(tau, an.M), an.gv))
    corner = tau @ an.vc
    if an.idx is None:
        ratio = jnp.min(jnp.where(an.pos, tau[:, None, :] * an.inv, jnp.inf), axis=-1)  # (N, NB)
    else:
        g = tau.T[an.idx]  # (NB, k, N): tau at each anchor's support
        ratio = jnp.min(jnp.where(an.pos[..., None], g * an.inv[..., None], jnp.inf), axis=1).T
    ratio = jnp.where(an.valid & jnp.isfinite(ratio), ratio, 0.0)
    rem = ratio * an.ub + jnp.max(tq[:, None, :] - ratio[..., None] * an.bq, axis=-1)  # (N, NB)
    rem = jnp.minimum(rem, corner[:, None] + jnp.minimum(0.0, ratio * an.coef))
    rem = jnp.where(an.valid, rem, jnp.inf)
    j = jnp.argmin(rem, axis=-1).astype(jnp.int32)
    rj = jnp.take_along_axis(ratio, j[:, None], axis=-1)[:, 0]
    return fib, corner, tq, j, rj


def _saw_value(fib, corner, tq, j, rj, ub, coef, bq):
    """The upper bound from the pieces of ``_saw_terms`` with (possibly newer) point values ub."""
    rem_fib = rj * ub[j] + jnp.max(tq - rj[..., None] * bq[j], axis=-1)
    rem_cor = corner + jnp.minimum(0.0, rj * coef[j])
    return jnp.minimum(fib, jnp.minimum(rem_fib, rem_cor))


def _saw_structure(tb: Tables, beliefs, an: _Anchors, config: PBVIConfig):
    """Sawtooth pieces of every successor (a, z) of every belief (N, S): each (N, A, Z[, A]),
    computed in chunks of ``upper_chunk`` successors."""
    A, S = tb.r.shape
    Z = tb.Oz.shape[1]
    per = A * Z
    rows = _rows(config, beliefs.shape[0] * per)

    def one(Bc):
        n = Bc.shape[0]
        tau = (_pred(tb.inp, Bc)[:, :, None, :] * tb.Oz[None]).reshape(n * per, S)
        out = _map_rows(lambda t: _saw_terms(tb, t, an), tau, rows)
        return tuple(x.reshape((n, A, Z) + x.shape[1:]) for x in out)

    return _map_rows(one, beliefs, max(1, rows // per))


def _upper_succ(tb: Tables, beliefs, an: _Anchors, ub, coef, config: PBVIConfig, full=None):
    """The upper bound at every successor P(z | b, a) b_az of beliefs (N, S) with point values ub (NB,): (N, A, Z).
    With ``upper_obs`` m < Z, the sawtooth is read at the m most likely observations of each (b, a) only, FIB
    (a valid bound too, and 0 at an impossible observation) at the others: Tag's successors have 2 possible
    observations of 30. ``full`` (a traced bool, e.g. at b0): every observation (a ``lax.cond``)."""
    A, S = tb.r.shape
    Z = tb.Oz.shape[1]
    m = config.upper_obs if isinstance(config.upper_obs, int) else Z
    if m >= Z:
        return _saw_value(*_saw_structure(tb, beliefs, an, config), ub, coef, an.bq)
    if full is not None:
        return jax.lax.cond(full, lambda: _upper_succ(tb, beliefs, an, ub, coef, config.replace(upper_obs=Z)),
                            lambda: _upper_succ(tb, beliefs, an, ub, coef, config))
    n = beliefs.shape[0]
    tau = _pred(tb.inp, beliefs)[:, :, None, :] * tb.Oz[None]  # (N, A, Z, S)
    top = jax.lax.top_k(jnp.sum(tau, axis=-1), m)[1]  # (N, A, m)
    sel = jnp.take_along_axis(tau, top[..., None], axis=2).reshape(n * A * m, S)
    terms = _map_rows(lambda t: _saw_terms(tb, t, an), sel, _rows(config, sel.shape[0]))
    u_sel = _saw_value(*terms, ub, coef, an.bq).reshape(n, A, m)
    fib = _fib_value(tb, tau)  # (N, A, Z)
    return fib.at[jnp.arange(n)[:, None, None], jnp.arange(A)[None, :, None], top].min(u_sel)


def _u_hom(tb: Tables, tau, an: _Anchors, config: PBVIConfig):
    """Upper bound, positively homogeneous, at unnormalised beliefs tau (N, S) -> (N,)."""
    if config.upper != "sawtooth":
        return _fib_value(tb, tau)
    terms = _map_rows(lambda t: _saw_terms(tb, t, an), tau, _rows(config, tau.shape[0]))
    return _saw_value(*terms, an.ub, an.coef, an.bq)


def _upper_q(tb: Tables, beliefs, an: _Anchors, config: PBVIConfig):
    """Upper-bound action values at beliefs (N, S): (N, A)."""
    A, S = tb.r.shape
    Z = tb.Oz.shape[1]
    n = beliefs.shape[0]
    tau = (_pred(tb.inp, beliefs)[:, :, None, :] * tb.Oz[None]).reshape(n * A * Z, S)
    u = _u_hom(tb, tau, an, config).reshape(n, A, Z)
    return beliefs @ tb.r.T + tb.inp.gamma * jnp.sum(u, axis=-1)


def _all_alphas(tb: Tables, st: PBVIState):
    """The lower bound's vectors: the belief slots then the A blind vectors, (K, S), (K,), (K,), (K, Z)."""
    A = tb.r.shape[0]
    NB, Z = st.successors.shape
    ar = jnp.arange(A, dtype=jnp.int32)
    blind_succ = jnp.broadcast_to((NB + ar)[:, None], (A, Z))  # "always a" loops on itself
    return (jnp.concatenate([st.alphas, tb.blind]), jnp.concatenate([st.actions, ar]),
            jnp.concatenate([st.belief_valid, jnp.ones((A,), bool)]), jnp.concatenate([st.successors, blind_succ]))


def _best_index(beliefs, al, av):
    v = jnp.where(av, beliefs @ al.T, _NEG)
    return jnp.argmax(v, axis=-1), jnp.max(v, axis=-1)


# beliefs per lower-backup call from which the observation lists' successor values are used: their (A, Z, L, K)
# gather costs as much as the dense product for a few beliefs (Tag, 2 beliefs, K = 268: 5.5 vs 1.5 ms on the CPU)
_OBS_LIST_BELIEFS = 8


def _lower_backup(tb: Tables, st: PBVIState, config: PBVIConfig, sel=None):
    """Full point-based backup at every belief of the set, or at the slots ``sel`` (n,) int32 (chunks of
    ``chunk`` beliefs); a slot keeps its vector where the backup is not better at its belief. Returns (alphas,
    actions, successors)."""
    A, S, Z, NB = _dims(tb, st)
    al, ac, av, sc = _all_alphas(tb, st)
    gamma = tb.inp.gamma

    inp = tb.inp
    n_sel = NB if sel is None else sel.shape[0]
    lists = inp.obs_idx is not None  # O as lists: sums over each (a, s')'s non-zero observations, O(S kO) not O(S Z)
    kO = inp.obs_idx.shape[-1] if lists else 0
    col = jnp.arange(S)[None, None, :, None]
    # the lists' successor values gather (A, Z, L, K) entries, which pays off over many beliefs only
    al_z = al.T[inp.obs_state] if lists and n_sel >= _OBS_LIST_BELIEFS else None  # rows of al^T: contiguous

    def succ_values(Bc):  # (C, A, Z, K): sum_s' P(s' | b, a) O[a, s', z] alpha_k(s')
        if al_z is not None:
            p = _pred(inp, Bc)  # (C, A, S')
            pz = jnp.take_along_axis(p, inp.obs_state.reshape(1, A, -1), axis=2).reshape((-1,) + inp.obs_state.shape)
            return jnp.einsum("cazl,azlk->cazk", pz * inp.obs_prob[None], al_z)
        tau = _pred(inp, Bc)[:, :, None, :] * tb.Oz[None]  # (C, A, Z, S') unnormalised successors
        return jnp.einsum("cazt,kt->cazk", tau, al)

    def obs_sum(idx):  # (C, A, Z) -> (C, A, S'): sum_z O[a, s', z] alpha_idx(a, z)(s')
        if lists:
            vz = jnp.take_along_axis(idx, inp.obs_idx.reshape(1, A, S * kO), axis=2).reshape(idx.shape[0], A, S, kO)
            return jnp.sum(al[vz, col] * inp.obs_val[None], axis=-1)
        if S > 256:  # an einsum: the product-then-sum took 7x longer (RockSample(5,7), 2 beliefs: 2.7 vs 0.37 ms)
            return jnp.einsum("cazs,azs->cas", al[idx], tb.Oz)
        return jnp.sum(al[idx] * tb.Oz[None], axis=2)  # small models (the A-POMDPs): the pipeline's programs

    def chunk_fn(Bc):
        vals = jnp.where(av, succ_values(Bc), _NEG)
        idx = jnp.argmax(vals, axis=-1)  # (C, A, Z)
        W = obs_sum(idx)  # (C, A, S'): sum_z O[a,s',z] alpha_idx(s')
        alpha_ca = tb.r[None] + gamma * _back(tb.inp, W)  # (C, A, S)
        q = jnp.einsum("cas,cs->ca", alpha_ca, Bc)
        a_new = jnp.argmax(q, axis=-1)
        new_alpha = jnp.take_along_axis(alpha_ca, a_new[:, None, None], axis=1)[:, 0]
        new_succ = jnp.take_along_axis(idx, a_new[:, None, None], axis=1)[:, 0].astype(jnp.int32)  # (C, Z)
        new_val = jnp.max(q, axis=-1)
        k_old, old_val = _best_index(Bc, al, av)
        keep = old_val > new_val
        return (jnp.where(keep[:, None], al[k_old], new_alpha),
                jnp.where(keep, ac[k_old], a_new.astype(jnp.int32)),
                jnp.where(keep[:, None], sc[k_old], new_succ))

    if sel is None:
        na, nc, ns = _map_rows(chunk_fn, st.beliefs, config.chunk or NB)
        v = st.belief_valid
        return (jnp.where(v[:, None], na, st.alphas), jnp.where(v, nc, st.actions),
                jnp.where(v[:, None], ns, st.successors))
    na, nc, ns = _map_rows(chunk_fn, st.beliefs[sel], config.chunk or sel.shape[0])
    v = st.belief_valid[sel]  # a slot twice in sel gets the same backup twice
    return (st.alphas.at[sel].set(jnp.where(v[:, None], na, st.alphas[sel])),
            st.actions.at[sel].set(jnp.where(v, nc, st.actions[sel])),
            st.successors.at[sel].set(jnp.where(v[:, None], ns, st.successors[sel])))


def _lower_sweeps(tb: Tables, st: PBVIState, config: PBVIConfig):
    """Evaluate the policy graph (action, successor vector per observation) by ``sweeps`` Jacobi
    sweeps; a node takes its new vector only where that is better at its own belief."""
    acts, succ, B, bvalid = st.actions, st.successors, st.beliefs, st.belief_valid
    NB = B.shape[0]
    Oa, ra, gamma = tb.inp.O[acts], tb.r[acts], tb.inp.gamma  # (NB, S', Z), (NB, S)
    inp = tb.inp
    if inp.sparse:
        A, S, k = inp.succ_idx.shape
        idx, val = inp.succ_idx[acts].reshape(NB, S * k), inp.succ_val[acts]

        def tdot(G):
            return jnp.sum(jnp.take_along_axis(G, idx, axis=1).reshape(NB, S, k) * val, axis=-1)
    else:
        def tdot(G):
            return _map_rows(lambda x: jnp.einsum("kst,kt->ks", inp.T[x[0]], x[1]), (acts, G),
                             config.sweep_chunk or NB)

    if inp.obs_idx is not None:  # sum over the non-zero observations of each (action, s') only
        S = Oa.shape[1]
        kO = inp.obs_idx.shape[-1]
        oz, ov = inp.obs_idx[acts], inp.obs_val[acts]  # (NB, S', kO)
        vec = jnp.take_along_axis(succ, oz.reshape(NB, S * kO), axis=1).reshape(NB, S, kO)
        col = jnp.arange(S)[None, :, None]

        def obs_sum(al):
            return jnp.sum(al[vec, col] * ov, axis=-1)
    elif B.shape[-1] > 256:  # O as (vector, Z, S') rows: half the time of the (vector, S', Z) form (RockSample(5,7))
        Oza = tb.Oz[acts]

        def obs_sum(al):
            return jnp.einsum("kzt,kzt->kt", al[succ], Oza)
    else:  # small models (the A-POMDPs): the pipeline's programs as before
        def obs_sum(al):
            return jnp.einsum("kzt,ktz->kt", al[succ], Oa)

    def sweep(_, al_nb):
        al = jnp.concatenate([al_nb, tb.blind])
        G = obs_sum(al)  # (NB, S')
        cand = ra + gamma * tdot(G)
        better = bvalid & (jnp.sum(cand * B, -1) >= jnp.sum(al_nb * B, -1))
        return jnp.where(better[:, None], cand, al_nb)

    return jax.lax.fori_loop(0, config.sweeps, sweep, st.alphas)


def _upper_backup(tb: Tables, st: PBVIState, config: PBVIConfig, sel=None):
    """With a grid, first its backups (``_grid_backup``; its corners lower the corner values); then the
    sawtooth backup at the beliefs (choosing each successor's anchor), ``sweeps`` cheap sweeps reusing those
    anchors, then (``corners``) a backup of the corner values. ``sel`` (n,) int32: back up those slots only
    (every slot stays an anchor). Returns (ub, vc, grid values or None)."""
    A, S, Z, NB = _dims(tb, st)
    B, bvalid, vc = st.beliefs, st.belief_valid, st.upper_corners
    gv = None
    if tb.grid is not None:
        gv = _grid_backup(tb, st.upper_grid, config)
        vc = jnp.minimum(vc, gv[tb.grid.corner])
    an = _anchors(tb, B, bvalid, st.upper_points, vc, config, gv)
    Bs = B if sel is None else B[sel]
    fib, cor, tq, j, rj = _saw_structure(tb, Bs, an, config)
    rb, gamma = Bs @ tb.r.T, tb.inp.gamma

    def sweep(_, ub):
        coef = jnp.where(bvalid, ub - B @ vc, 0.0)
        q = rb + gamma * jnp.sum(_saw_value(fib, cor, tq, j, rj, ub, coef, an.bq), axis=-1)
        if sel is None:
            return jnp.where(bvalid, jnp.minimum(ub, jnp.max(q, axis=-1)), ub)
        return ub.at[sel].min(jnp.where(bvalid[sel], jnp.max(q, axis=-1), jnp.inf))

    ub = jax.lax.fori_loop(0, max(1, config.sweeps), sweep, st.upper_points)
    return ub, _corner_backup(tb, B, bvalid, ub, vc, config, gv), gv


def _corner_backup(tb: Tables, B, bvalid, ub, vc, config: PBVIConfig, gv=None):
    """With ``corners`` (resolved), one backup of the corner values vc (S,) through the sawtooth of the
    point set (B, ub); vc unchanged otherwise."""
    S = B.shape[-1]
    if not config.resolved(S).corners:
        return vc
    an = _anchors(tb, B, bvalid, ub, vc, config, gv)
    eye = jnp.eye(S, dtype=B.dtype)
    cterms = _saw_structure(tb, eye, an, config)  # the corners are beliefs too
    qc = tb.r.T + tb.inp.gamma * jnp.sum(_saw_value(*cterms, ub, an.coef, an.bq), axis=-1)
    return jnp.minimum(vc, jnp.max(qc, axis=-1))


def _grid_backup(tb: Tables, gv, config: PBVIConfig):
    """Bellman backups of the grid's upper values through the Freudenthal interpolation of each successor
    (the min with its FIB value), each kept only where lower, until no value falls by more than
    ``grid_tol * max(1, |value|)`` or ``grid_sweeps`` sweeps: (G,) -> (G,). The grid reads neither the
    belief set nor the point values, so once converged an iteration costs one sweep."""
    g, gamma = tb.grid, tb.inp.gamma

    def body(c):
        u, _, it = c
        succ = jnp.minimum(g.fib, ugrid.interpolate(g.idx, g.w, u))  # (G, A, Z)
        un = jnp.minimum(u, jnp.max(g.rg + gamma * jnp.sum(succ, axis=-1), axis=-1))
        return un, jnp.max(u - un), it + 1

    def cond(c):
        u, res, it = c
        return (it < config.grid_sweeps) & (res > config.grid_tol * jnp.maximum(1.0, jnp.max(jnp.abs(u))))

    return jax.lax.while_loop(cond, body, (gv, jnp.asarray(jnp.inf, gv.dtype), jnp.int32(0)))[0]


def _expand(tb: Tables, st: PBVIState, key, config: PBVIConfig) -> PBVIState:
    """One step of every walker; new beliefs farther than ``min_dist`` from the set fill free slots."""
    A, S, Z, NB = _dims(tb, st)
    NW = st.walkers.shape[0]
    k_u, k_a, k_z = jax.random.split(key, 3)
    al, ac, av, sc = _all_alphas(tb, st)
    an = _anchors(tb, st.beliefs, st.belief_valid, st.upper_points, st.upper_corners, config,
                  st.upper_grid if tb.grid is not None else None)
    wb = st.walkers
    a_lb = ac[_best_index(wb, al, av)[0]]
    a_ub = jnp.argmax(_upper_q(tb, wb, an, config), axis=-1).astype(jnp.int32)
    a_rand = jax.random.randint(k_a, (NW,), 0, A, dtype=jnp.int32)
    u = jax.random.uniform(k_u, (NW,))
    a = jnp.where(u < config.explore, a_rand, jnp.where(u < config.explore + config.ub_greedy, a_ub, a_lb))
    tau = _pred(tb.inp, wb)[jnp.arange(NW), a][:, None, :] * tb.Oz[a]  # (NW, Z, S)
    pz = jnp.sum(tau, axis=-1)  # (NW, Z)
    w = jnp.maximum(pz, 0.0)
    if config.obs_sampling == "gap":  # towards successors whose bounds disagree (homogeneous: scaled by P(z))
        flat = tau.reshape(NW * Z, S)
        gap = (_u_hom(tb, flat, an, config) - jnp.max(jnp.where(av, flat @ al.T, _NEG), axis=-1)).reshape(NW, Z)
        gap = jnp.where(pz > 0, jnp.maximum(gap, 0.0), 0.0)
        tot = jnp.sum(gap, axis=-1, keepdims=True)
        w = jnp.where(tot > 0, gap / jnp.maximum(tot, 1e-30) + 0.1 * w, w)
    z = jax.random.categorical(k_z, jnp.log(w), axis=-1)
    nb = tau[jnp.arange(NW), z] / jnp.maximum(pz[jnp.arange(NW), z], 1e-30)[:, None]  # (NW, S)
    nb_k, nb_lb = _best_index(nb, al, av)
    nb_ub = _u_hom(tb, nb, an, config)  # FIB alone without the sawtooth

    def add(i, c):
        B, bvalid, nfill, alphas, acts, succ, ub, wslot = c
        dist = jnp.where(bvalid, jnp.sum(jnp.abs(B - nb[i]), axis=-1), jnp.inf)
        d = jnp.min(dist)
        ok = (d > config.min_dist) & (nfill < NB)
        slot = jnp.minimum(nfill, NB - 1)
        wslot = wslot.at[i].set(jnp.where(ok, slot, jnp.argmin(dist)).astype(jnp.int32))
        k = nb_k[i]
        B = jnp.where(ok, B.at[slot].set(nb[i]), B)
        bvalid = jnp.where(ok, bvalid.at[slot].set(True), bvalid)
        alphas = jnp.where(ok, alphas.at[slot].set(al[k]), alphas)
        acts = jnp.where(ok, acts.at[slot].set(ac[k]), acts)
        succ = jnp.where(ok, succ.at[slot].set(sc[k]), succ)
        ub = jnp.where(ok, ub.at[slot].set(nb_ub[i]), ub)
        return B, bvalid, nfill + ok.astype(jnp.int32), alphas, acts, succ, ub, wslot

    B, bvalid, nfill, alphas, acts, succ, ub, wslot = jax.lax.fori_loop(
        0, NW, add, (st.beliefs, st.belief_valid, st.n_filled, st.alphas, st.actions, st.successors, st.upper_points,
                     st.walker_slots))
    wt = st.walker_steps + 1
    # restart after ``horizon`` steps, or where the bounds already agree (HSVI's trial end: nothing to learn
    # below, e.g. an absorbing goal), so walkers keep reaching beliefs where the gap is
    restart = (wt >= config.horizon) | _converged(nb_lb, nb_ub, config)
    return st.replace(beliefs=B, belief_valid=bvalid, n_filled=nfill, alphas=alphas, actions=acts, successors=succ,
                      upper_points=ub, walkers=jnp.where(restart[:, None], tb.inp.b0[None], nb),
                      walker_steps=jnp.where(restart, 0, wt), walker_slots=wslot)


def _bounds(tb: Tables, st: PBVIState, config: PBVIConfig):
    """(lower, upper) at b0: the best vector's value, and min(st.upper, the point set's and the grid's values
    there). ``st.upper`` starts as b0's informed value (``init``: ``_start_value`` or its lookahead, read once), so
    the upper bound never rises and a lookahead's value is kept with ``upper="fib"`` too."""
    al, _, av, _ = _all_alphas(tb, st)
    b0 = tb.inp.b0
    lo = jnp.max(jnp.where(av, al @ b0, _NEG))
    up = st.upper
    if config.upper == "sawtooth":
        up = jnp.minimum(up, st.upper_points[0])
    if tb.grid is not None:
        up = jnp.minimum(up, ugrid.interpolate(*ugrid.interpolation(b0[None], config.resolved(b0.shape[-1]).grid),
                                               st.upper_grid)[0])
    return lo, up


def _converged(lo, up, config: PBVIConfig):
    return (up - lo) <= config.atol + config.tol * jnp.maximum(jnp.abs(lo), jnp.abs(up))


def init(tb: Tables, key, config: PBVIConfig) -> PBVIState:
    """Initial state: b0 alone in the set, its best blind vector, FIB upper value."""
    A, S, Z, NB = _dims(tb, None, config)
    dt, b0 = tb.r.dtype, tb.inp.b0
    k0 = jnp.argmax(tb.blind @ b0).astype(jnp.int32)
    up0 = _start_value(tb, b0) if not config.upper_lookahead else _lookahead_upper(tb, b0[None],
                                                                                    config.upper_lookahead)[0]
    vc = jnp.max(tb.Qf, axis=0) if tb.W is None else _start_value(tb, jnp.eye(S, dtype=dt))
    if config.upper_lookahead:  # b0 a corner (the A-POMDPs): its value is b0's (else the programs as before)
        vc = jnp.where(b0 >= 1.0, jnp.minimum(vc, up0), vc)
    st = PBVIState(
        beliefs=jnp.zeros((NB, S), dt).at[0].set(b0), belief_valid=jnp.zeros((NB,), bool).at[0].set(True),
        n_filled=jnp.int32(1), alphas=jnp.zeros((NB, S), dt).at[0].set(tb.blind[k0]),
        actions=jnp.zeros((NB,), jnp.int32).at[0].set(k0),
        successors=jnp.zeros((NB, Z), jnp.int32).at[0].set(NB + k0),
        upper_points=jnp.zeros((NB,), dt).at[0].set(up0), upper_corners=vc,
        upper_grid=tb.grid.init if tb.grid is not None else jnp.zeros((0,), dt),
        walkers=jnp.broadcast_to(b0, (config.n_walkers, S)), walker_steps=jnp.zeros((config.n_walkers,), jnp.int32),
        walker_slots=jnp.zeros((config.n_walkers,), jnp.int32),
        lower=jnp.zeros((), dt), upper=up0, stall_lower=jnp.zeros((), dt), stall_upper=up0,
        stall_since=jnp.int32(0), iteration=jnp.int32(0), key=key)
    lo, up = _bounds(tb, st, config)
    return st.replace(lower=lo, upper=up, stall_lower=lo, stall_upper=up)


def _backup_slots(st: PBVIState, key, n: int):
    """The slots of a local backup (n,) int32: b0 (slot 0), the walkers' slots, then random filled slots."""
    rand = jax.random.randint(key, (max(0, n - 1 - st.walker_slots.shape[0]),), 0, st.n_filled, dtype=jnp.int32)
    return jnp.concatenate([jnp.zeros((1,), jnp.int32), st.walker_slots, rand])[:n]


def _trial_step(tb: Tables, st: PBVIState, config: PBVIConfig) -> PBVIState:
    """``expansion="trials"``: ``n_trials`` trials descend from b0 side by side (a ``while_loop`` over depth, at
    most ``trial_depth``, while any trial is alive); each new belief joins the set where it is new (``_insert``;
    else the trial's backups go to the nearest slot, while the trial itself goes on from its own belief). Then a
    ``fori_loop`` from the deepest level up backs up both bounds at the level's slots only (lower: the full
    point-based backup with Perseus' keep rule; upper: one sawtooth backup of the point values, the anchors
    those of the step's start), then the policy-graph sweeps, the grid and the corner values as in ``step``.
    Per level: slots (D+1, NT) int32, alive (D+1, NT) bool."""
    A, S, Z, NB = _dims(tb, st)
    NT, D = config.n_trials, config.trial_depth
    saw = config.upper == "sawtooth"
    key, k_d = jax.random.split(st.key)
    gamma, b0 = tb.inp.gamma, tb.inp.b0
    al, ac, av, sc = _all_alphas(tb, st)
    gv = st.upper_grid if tb.grid is not None else None
    an = _anchors(tb, st.beliefs, st.belief_valid, st.upper_points, st.upper_corners, config, gv)
    eps = config.trial_gap * jnp.maximum(st.upper - st.lower, 0.0)
    rows = jnp.arange(NT)
    proj = jax.random.normal(jax.random.PRNGKey(17), (S, 8), b0.dtype)  # for the nearest-slot search

    def descend(c):
        d, ins, slots, alive, b, k = c
        live = alive[d]
        if saw:  # (NT, A, Z): the upper bound at each P(z | b, a) b_az
            u = _upper_succ(tb, b, an, an.ub, an.coef, config, full=d == 0)
        else:
            tau_all = (_pred(tb.inp, b)[:, :, None, :] * tb.Oz[None]).reshape(NT * A * Z, S)
            u = _fib_value(tb, tau_all).reshape(NT, A, Z)
        a = jnp.argmax(b @ tb.r.T + gamma * jnp.sum(u, axis=-1), axis=-1)
        tau = _pred(tb.inp, b)[rows, a][:, None, :] * tb.Oz[a]  # (NT, Z, S) unnormalised successors
        pz = jnp.sum(tau, axis=-1)
        lv = jnp.where(av, tau.reshape(NT * Z, S) @ al.T, _NEG).reshape(NT, Z, -1)  # (NT, Z, K)
        gap = u[rows, a] - jnp.max(lv, axis=-1)  # P(z) (upper - lower) at each successor
        excess = jnp.where(pz > 0, gap - pz * eps * gamma ** -(d + 1.0), -jnp.inf)  # P(z) (gap - target)
        k, kz = jax.random.split(k)
        zs = jax.random.categorical(kz, jnp.log(jnp.maximum(excess, 0.0)), axis=-1)
        z = jnp.where(rows == 0, jnp.argmax(excess, axis=-1), zs)
        ok = live & (excess[rows, z] > 0)
        p = jnp.maximum(pz[rows, z], 1e-30)
        nb = tau[rows, z] / p[:, None]
        ins, new_slots = _insert(ins, nb @ proj, nb, ok, jnp.argmax(lv[rows, z], axis=-1), u[rows, a, z] / p,
                                 al, ac, sc, config)
        return d + 1, ins, slots.at[d + 1].set(new_slots), alive.at[d + 1].set(ok), jnp.where(ok[:, None], nb, b0), k

    ins = (st.beliefs, st.beliefs @ proj, st.belief_valid, st.n_filled, st.alphas, st.actions, st.successors,
           st.upper_points)
    c = (jnp.int32(0), ins, jnp.zeros((D + 1, NT), jnp.int32), jnp.zeros((D + 1, NT), bool).at[0].set(True),
         jnp.broadcast_to(b0, (NT, S)), k_d)
    depth, ins, slots, alive, _, _ = jax.lax.while_loop(lambda c: (c[0] < D) & jnp.any(c[3][c[0]]), descend, c)
    B, _, bvalid, nfill, alphas, acts, succ, ub = ins
    st = st.replace(beliefs=B, belief_valid=bvalid, n_filled=nfill, alphas=alphas, actions=acts, successors=succ,
                    upper_points=ub, key=key)
    base = an.B @ an.vc  # the anchors are the step's start set (their slots do not move)

    def level(i, s):
        d = depth - i  # depth, depth - 1, ..., 0
        sel, live = slots[d], alive[d]

        def backup(s):
            alphas, acts, succ = _lower_backup(tb, s, config, sel)
            s = s.replace(alphas=alphas, actions=acts, successors=succ)
            if not saw:
                return s
            ub = s.upper_points
            coef = jnp.where(an.valid, ub - base, 0.0)
            Bs = s.beliefs[sel]
            u = _upper_succ(tb, Bs, an, ub, coef, config, full=d == 0)
            q = Bs @ tb.r.T + gamma * jnp.sum(u, axis=-1)
            return s.replace(upper_points=ub.at[sel].min(jnp.where(live, jnp.max(q, axis=-1), jnp.inf)))

        return jax.lax.cond(jnp.any(live), backup, lambda s: s, s)

    st = jax.lax.fori_loop(0, depth + 1, level, st)
    if config.sweeps > 0:
        st = st.replace(alphas=_lower_sweeps(tb, st, config))
    if saw:
        vc = st.upper_corners
        if tb.grid is not None:
            gv = _grid_backup(tb, st.upper_grid, config)
            vc = jnp.minimum(vc, gv[tb.grid.corner])
            st = st.replace(upper_grid=gv)
        st = st.replace(upper_corners=_corner_backup(tb, st.beliefs, st.belief_valid, st.upper_points, vc, config,
                                                     gv))
    return st


def _insert(ins, sig_new, items, ok, k_new, ub_new, al, ac, sc, config: PBVIConfig):
    """Add beliefs items (P, S) where ``ok`` (P,) to the set ins = (B, sig, valid, n_filled, alphas, actions,
    successors, upper points), sig (NB, 8) the beliefs' random projections: an item within ``min_dist`` (L1) of
    its nearest slot by projection (sig_new (P, 8)) takes that slot; else a free slot, initialised with vector
    k_new (P,) of (al, ac, sc) and upper value ub_new (P,); a full set: the nearest slot. Returns (ins, slots
    (P,) int32; 0 where not ok)."""
    NB = ins[0].shape[0]

    def add(i, c):
        (B, sig, bvalid, nfill, alphas, acts, succ, ub), slots = c
        j = jnp.argmin(jnp.where(bvalid, jnp.sum(jnp.abs(sig - sig_new[i]), axis=-1), jnp.inf))
        same = jnp.sum(jnp.abs(B[j] - items[i])) <= config.min_dist
        new = ok[i] & ~same & (nfill < NB)
        slot = jnp.where(new, nfill, j)
        k = k_new[i]
        put = lambda x, v: x.at[slot].set(jnp.where(new, v, x[slot]))  # noqa: E731 - in place, no copy of x
        B, sig, bvalid = put(B, items[i]), put(sig, sig_new[i]), put(bvalid, True)
        alphas, acts, succ, ub = put(alphas, al[k]), put(acts, ac[k]), put(succ, sc[k]), put(ub, ub_new[i])
        return ((B, sig, bvalid, nfill + new.astype(jnp.int32), alphas, acts, succ, ub),
                slots.at[i].set(jnp.where(ok[i], slot, 0).astype(jnp.int32)))

    return jax.lax.fori_loop(0, items.shape[0], add, (ins, jnp.zeros((items.shape[0],), jnp.int32)))


def step(tb: Tables, st: PBVIState, config: PBVIConfig) -> PBVIState:
    """One iteration: lower backup (+ sweeps), upper backup, expansion, bounds at b0, stall bookkeeping
    (``expansion="trials"``: ``_trial_step`` in place of the first three)."""
    if config.expansion == "trials":
        return _step_end(tb, _trial_step(tb, st, config), config)
    if config.backup_beliefs is None or config.backup_beliefs >= st.beliefs.shape[0]:
        key, k_e = jax.random.split(st.key)
        sel = None
    else:
        key, k_e, k_b = jax.random.split(st.key, 3)
        sel = _backup_slots(st, k_b, config.backup_beliefs)
    alphas, acts, succ = _lower_backup(tb, st, config, sel)
    st = st.replace(alphas=alphas, actions=acts, successors=succ, key=key)
    if config.sweeps > 0:
        st = st.replace(alphas=_lower_sweeps(tb, st, config))
    if config.upper == "sawtooth":
        ub, vc, gv = _upper_backup(tb, st, config, sel)
        st = st.replace(upper_points=ub, upper_corners=vc, **({} if gv is None else {"upper_grid": gv}))
    return _step_end(tb, _expand(tb, st, k_e, config), config)


def _step_end(tb: Tables, st: PBVIState, config: PBVIConfig) -> PBVIState:
    """Bounds at b0, iteration count and stall bookkeeping after an iteration's backups and expansion."""
    lo, up = _bounds(tb, st, config)
    # stall detection: reference bounds move on when either bound moved by more than stall_tol
    moved = (jnp.abs(lo - st.stall_lower) + jnp.abs(up - st.stall_upper)) > config.stall_tol * jnp.maximum(
        1.0, jnp.maximum(jnp.abs(lo), jnp.abs(up)))
    it = st.iteration + 1
    return st.replace(lower=lo, upper=up, iteration=it, stall_lower=jnp.where(moved, lo, st.stall_lower),
                      stall_upper=jnp.where(moved, up, st.stall_upper),
                      stall_since=jnp.where(moved, it, st.stall_since))


def is_finished(st: PBVIState, config: PBVIConfig, stall: bool = True):
    """Converged (gap within tolerance) or, with ``stall``, stalled (no bound moved for ``stall_iter``)."""
    fin = _converged(st.lower, st.upper, config)
    if stall:
        fin = fin | (st.iteration - st.stall_since >= config.stall_iter)
    return fin


def run(tb: Tables, st: PBVIState, config: PBVIConfig, it_limit, stall: bool = True) -> PBVIState:
    """``step`` until ``is_finished`` or ``it_limit`` iterations in all (a ``while_loop``)."""
    return jax.lax.while_loop(lambda s: (s.iteration < it_limit) & ~is_finished(s, config, stall),
                              lambda s: step(tb, s, config), st)


def finish(tb: Tables, st: PBVIState, config: PBVIConfig) -> Policy:
    """The ``Policy`` of a state: every distinct vector (or the ``n_alphas`` best supported), the bounds."""
    al, ac, av, _ = _all_alphas(tb, st)
    al, ac, av = _compact(al, ac, av, st.beliefs, st.belief_valid, tb.inp.b0, config.n_alphas)
    lo = jnp.max(jnp.where(av, al @ tb.inp.b0, _NEG))
    return Policy(alphas=al, actions=ac, valid=av, lower=lo, upper=st.upper, iterations=st.iteration,
                  converged=_converged(lo, st.upper, config))


def solve_kernel(inp: SolverInputs, key, config: PBVIConfig) -> Policy:
    """The whole solve of one model (prepare, init, run to ``max_iter``, finish): pure, jit/vmap-able."""
    tb = prepare(inp, config)
    return finish(tb, run(tb, init(tb, key, config), config, config.max_iter), config)


_COMPACT_ELEMS = 1 << 22  # elements of one block of duplicate-detection differences (16 MiB in float32)


def _compact_rows(K: int, S: int) -> int:
    """Vectors per block of ``_compact``'s duplicate detection: (rows, K, S) differences at most
    ``_COMPACT_ELEMS`` (XLA materialises them on the CPU: (K, K, S) was 263 MiB at K=140, S=3328)."""
    return int(max(1, min(K, _COMPACT_ELEMS // max(1, K * S))))


_DUP_CANDIDATES = 8  # earlier vectors checked exactly per vector when the projections prefilter them


def _duplicates(al, av):
    """(K,) bool: vector i is within 1e-7 * scale (max norm) of a valid earlier vector j < i.

    Small sets compare every pair ((rows, K, S) differences per block). Large ones (K^2 S above
    ``_COMPACT_ELEMS``: 12 s at K = 1,036, S = 3,328 on the CPU) first keep the pairs that agree within the
    tolerance at the 8 entries of widest spread over the vectors (the same comparison as the full one, so a
    necessary condition), compare the ``_DUP_CANDIDATES`` earliest such j per i exactly, and fall back to
    every pair (``lax.cond``) only where an i has more candidates and none of those was a duplicate: the same
    answer, O(K^2 + K S) instead of O(K^2 S)."""
    K, S = al.shape
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(jnp.where(av[:, None], al, 0.0))))
    tol = 1e-7 * scale

    def dup_rows(x):  # vector i duplicates a valid earlier j: (r, K, S) differences per block of r rows
        ai, i = x
        same = jnp.max(jnp.abs(ai[:, None, :] - al[None]), axis=-1) <= tol  # (r, K)
        return jnp.any(same & (jnp.arange(K)[None, :] < i[:, None]) & av[None, :], axis=-1)

    def full():
        return _map_rows(dup_rows, (al, jnp.arange(K)), _compact_rows(K, S))

    if K * K * S <= _COMPACT_ELEMS:
        return full()
    big, small = jnp.where(av[:, None], al, -jnp.inf), jnp.where(av[:, None], al, jnp.inf)
    spread = jnp.max(big, axis=0) - jnp.min(small, axis=0)  # (S,)
    x = al[:, jax.lax.top_k(jnp.where(jnp.isfinite(spread), spread, 0.0), min(8, S))[1]]  # (K, 8)
    m = min(_DUP_CANDIDATES, K)

    def cand_rows(c):  # per block of rows i: the earliest m candidates j, checked exactly; the candidate count
        xi, ai, i = c
        cand = (jnp.all(jnp.abs(xi[:, None, :] - x[None]) <= tol, axis=-1)
                & (jnp.arange(K)[None, :] < i[:, None]) & av[None, :])  # (r, K)
        key, j = jax.lax.top_k(jnp.where(cand, K - jnp.arange(K)[None, :], 0), m)  # (r, m)
        same = jnp.max(jnp.abs(ai[:, None, :] - al[j]), axis=-1) <= tol
        return jnp.any(same & (key > 0), axis=-1), jnp.sum(cand, axis=-1)

    dup, n_cand = _map_rows(cand_rows, (x, al, jnp.arange(K)), max(1, _COMPACT_ELEMS // (K * x.shape[1] + m * S)))
    unsure = jnp.any((n_cand > m) & ~dup)
    return jax.lax.cond(unsure, full, lambda: dup)


def _compact(al, ac, av, B, bvalid, b0, n_alphas):
    """Drop duplicate vectors; with ``n_alphas`` keep the most-supported ones (b0's best always)."""
    K, S = al.shape
    av = av & ~_duplicates(al, av)
    if n_alphas is None or n_alphas >= K:
        return al, ac, av
    v = jnp.where(av[None, :], B @ al.T, _NEG)  # (NB, K)
    win = jnp.argmax(v, axis=-1)
    support = jnp.zeros((K,), jnp.float32).at[win].add(bvalid.astype(jnp.float32))
    k0 = jnp.argmax(jnp.where(av, al @ b0, _NEG))
    prio = jnp.where(av, support + 0.5, -1.0).at[k0].set(1e9)  # unsupported but valid vectors last
    _, keep = jax.lax.top_k(prio, n_alphas)
    return al[keep], ac[keep], av[keep]


@functools.lru_cache(maxsize=None)
def _solve_with_tables(config: PBVIConfig):
    """``solve_kernel`` of one model, jitted, also returning its ``Tables`` (for ``search_bound``)."""

    def fn(inp, key):
        tb = prepare(inp, config)
        return finish(tb, run(tb, init(tb, key, config), config, config.max_iter), config), tb

    return solver_jit(fn)


def solve_searched(inp: SolverInputs, config: PBVIConfig, key, clock: Callable[[], float] = time.perf_counter,
                   log: Callable[[str], None] | None = None):
    """One model's solve (``solve_kernel`` at ``config``, e.g. a memory plan's) then ``search_bound``:
    (policy, ``SearchResult`` or None)."""
    pol, tb = _solve_with_tables(config.replace(upper_search=0, upper_search_time=None))(inp, key)  # one program
    return search_bound(tb, jax.block_until_ready(pol), config, clock=clock, log=log)


def solve_kernel_batch(inp: SolverInputs, keys, config: PBVIConfig) -> Policy:
    """``solve_kernel`` vmapped over a stacked batch of inputs and keys (leading axis N)."""
    return jax.vmap(functools.partial(solve_kernel, config=config))(inp, keys)


@functools.lru_cache(maxsize=None)
def batch_solver(config: PBVIConfig, map_fn: Callable | None = jax.vmap):
    """Jitted ``fn(inputs, keys) -> Policy`` solving a stacked batch with ``map_fn`` (``jax.vmap``; or e.g.
    a ``lax.map`` to trade speed for memory) over ``solve_kernel``; ``map_fn=None``: one model, one key.
    The vmapped and the single solve go through ``fabric_jax.jitcache`` (a traced-program cache while one is
    configured, e.g. in the pipeline; plain ``jax.jit`` otherwise)."""
    if map_fn is None or map_fn is jax.vmap:
        from fabric_jax import jitcache

        fn = solve_kernel if map_fn is None else solve_kernel_batch
        return _ConfiguredSolve(solver_jit(fn, jit=jitcache.jit, static_argnames=("config",)), config)
    return solver_jit(map_fn(functools.partial(solve_kernel, config=config)))


class _ConfiguredSolve(NamedTuple):
    """A jitted solve with its static ``config`` bound: ``fn(inputs, keys)`` and ``fn.lower(inputs, keys)``."""

    fn: Callable
    config: PBVIConfig

    def __call__(self, inp, keys):
        return self.fn(inp, keys, config=self.config)

    def lower(self, inp, keys):
        return self.fn.lower(inp, keys, config=self.config)


_NO_LIBRARY_FUSION = {"xla_cpu_experimental_ynn_fusion_type": ""}


@functools.lru_cache(maxsize=None)
def _compiler_options(platform: str) -> tuple:
    """XLA options for the solver's programs on ``platform``: on the CPU, no library (YNNPACK) fusions.

    Those fusions take materialised inputs, so XLA holds each sparse-T gather (A, S, k, beliefs) beside its
    broadcast weights, and in the solve's while-loop several such buffers at once: RockSample(5,7), 64
    beliefs: 262 MiB for the loop (XLA memory analysis) vs 88 MiB without them, and 0.26 vs 0.22 CPU s a
    step. Empty where this jaxlib does not know the option (probed once)."""
    if platform != "cpu":
        return ()
    try:
        jax.jit(lambda x: x + 1, compiler_options=_NO_LIBRARY_FUSION).lower(jnp.zeros(())).compile()
    except Exception:  # noqa: BLE001 - an XLA without the option: its defaults
        return ()
    return tuple(_NO_LIBRARY_FUSION.items())


#: Matrix products of the solver's programs: full float32. JAX's default on NVIDIA Ampere and later (A100, H100,
#: H200) rounds float32 inputs to TensorFloat-32 (10-bit mantissa, unit roundoff 4.9e-4): ~0.07 on a value of 140,
#: compounded through the delayed-state tables, more than the bounds' certified gap (the user-study A-POMDP on an
#: H200 reported an upper bound of 141.57 above its four-step table's 140.70 at b0). The CPU's float32 is unchanged.
SOLVER_MATMUL_PRECISION = "highest"


def exact_matmuls(fn):
    """``fn`` tracing its matrix products at ``SOLVER_MATMUL_PRECISION`` (``jax.default_matmul_precision``), so
    bounds computed on a GPU are float32's, not TensorFloat-32's."""
    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision(SOLVER_MATMUL_PRECISION):
            return fn(*args, **kwargs)

    return wrapped


def solver_jit(fn, jit: Callable = jax.jit, **kw):
    """``jit`` (``jax.jit``, or e.g. ``fabric_jax.jitcache.jit``) of ``exact_matmuls(fn)`` with the solver's compiler
    options for the default backend (``_compiler_options``)."""
    opts = dict(_compiler_options(jax.default_backend()))
    return jit(exact_matmuls(fn), compiler_options=opts or None, **kw)


# --------------------------------------------------------------------------- memory


class MemoryLimitError(ValueError):
    """The solve cannot fit its memory limit; the message gives the estimate and what to change."""


class MemoryPlan(NamedTuple):
    """A config with the chunk sizes fixed, its peak-memory estimate (bytes), the limit (bytes) and the
    terms of the estimate (dict name -> bytes, per model)."""

    config: PBVIConfig
    estimate: int
    limit: int
    terms: dict


def default_memory_limit(device=None) -> int:
    """Half the device's memory: the accelerator's ``bytes_limit`` where reported, else the host's RAM."""
    device = device or jax.devices()[0]
    try:
        stats = device.memory_stats() or {}
    except Exception:  # noqa: BLE001 - backends without memory stats
        stats = {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"]) // 2
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")) // 2
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return 4 << 30


def _fmt(b: float) -> str:
    return f"{b / 2**20:.0f} MiB" if b < 2**30 else f"{b / 2**30:.2f} GiB"


def _saw_row_bytes(f, NB, kA, A, S, G) -> int:
    """Bytes per successor row of a sawtooth chunk: the (NB, kA) ratio terms (XLA materialises them twice,
    e.g. S = 73; for S = 12 it fuses the minimum and the term is ~10x what it holds), remainders and masks over
    the NB anchors, FIB's action values; with a grid (G > 0) the Freudenthal interpolation's O(S^2) order.
    Checked against XLA's memory analysis of the compiled solve (tests/test_pbvi_sparse_model.py)."""
    return f * (2 * NB * kA + 4 * NB + 2 * A + 2 * S) + (2 * f * S * S if G else 0)


def _terms(config: PBVIConfig, A, S, Z, k_s, k_p, f, C, R, W, dense_t=True, obs_l=0):
    config = config.resolved(S)
    NB, NW = config.n_beliefs, config.n_walkers
    NU = _backed_up(config)  # beliefs backed up per call
    kA = min(S, config.anchor_support or S)
    K = NB + A
    saw = config.upper == "sawtooth"
    sparse = k_s > 0
    G = ugrid.grid_size(S, config.grid) if saw and config.grid else 0
    t = {
        "model (T, R, O)": (f * (2 * A * S * S + 2 * A * S * Z) if dense_t else f * (A * S + 2 * A * S * Z))
                           + (4 + f) * A * S * (k_s + k_p),
        "state (beliefs, vectors, bounds; x2 loop buffers)": 2 * (f * (2 * NB * S + NB + NW * S + S + 3 * A * S)
                                                                   + 4 * (NB * Z + NB)),
        "sawtooth structure": (NU + (S if config.corners else 0)) * A * Z * (3 * f + 4 + f * A) if saw else 0,
        "upper grid (vertices, weights; values x2)": G * A * Z * ((4 + f) * S + f) + f * G * (A + 3),
    }
    trans = {
        "blind policies (LU)" if dense_t else "blind policies (iterated)": f * (2 * A * S * S if dense_t else 3 * A * S),
        "FIB iteration": f * (2 * A * S * Z * A + (Z * A * A * S * k_s if sparse else 0)),
        "lower backup chunk": C * _per_belief(f, A, S, Z, K) + f * (K * S + K * A * Z * obs_l),
        "policy-graph sweeps": f * (NB * (3 * Z * S + 3 * S) + (NB * S * k_s * 2 if sparse else W * S * S)),
        "sawtooth chunk": R * _saw_row_bytes(f, NB, kA, A, S, G) if saw else 0,
        # trials: the paths and their copy as items (P, S), the items' values (P, K) and projections (P, 8), the
        # set's projections (NB, 8), one level's successors (NT, A | Z, S) and their values (NT Z, K)
        "expansion": (f * NW * A * Z * S * 2 if config.expansion == "walkers" else
                      f * (_trial_items(config) * (2 * S + K + 8) + NB * 8
                           + config.n_trials * ((A + Z) * S + Z * K)))
                     + (R * _saw_row_bytes(f, NB, kA, A, S, G) if saw else 0),
        # finish: duplicate detection in blocks of rows (the (rows, K, S) differences, (rows, K) masks) beside
        # copies of the (K, S) vectors, and with n_alphas the (NB, K) support values
        "grid sweep / grid tables": f * G * A * Z * 4 * S + (3 * f * min(G * A * Z, _grid_rows(S)) * S * S if G else 0),
        "policy compaction": (f + 1) * _compact_rows(K, S) * K * (S + 1) + 2 * f * K * (S + 1)
                             + (f * NB * K if config.n_alphas else 0),
    }
    delay = _delay_for(config, (A, S, Z), dense_t)
    if delay >= 2:  # the vectors stay (Tables); the deepest table's build is prepare's peak
        t["delayed-state vectors"] = sum(udelay.delayed_bytes(S, A, Z, j, f)[2] for j in range(2, delay + 1))
        trans[f"delayed-state table, k = {delay} (prepare)"] = udelay.delayed_bytes(S, A, Z, delay, f)[1]
    return t, trans


def _per_belief(f, A, S, Z, K) -> int:
    """Bytes per belief of a lower-backup chunk: successors, their values, the new vectors."""
    return f * (3 * A * Z * S + A * Z * K + 3 * A * S)


def _trial_items(config: PBVIConfig) -> int:
    """Beliefs on the paths of one iteration's trials (without b0)."""
    return config.n_trials * (config.trial_depth + 1)


def _backed_up(config: PBVIConfig) -> int:
    """Beliefs one lower / upper backup call covers: the whole set, ``backup_beliefs``, or a trial level."""
    NB = config.n_beliefs
    if config.expansion == "trials":
        return min(NB, config.n_trials)
    return min(NB, config.backup_beliefs or NB)


# Chunk working sets on the CPU where the config leaves the chunks to the plan: blocks that stay near the caches are
# faster than one block as large as the memory allows (RockSample(5,7), 256 beliefs, CPU s per lower / sawtooth
# backup: 256 beliefs at once 0.84, 8 (16 MiB) 0.34; 9,216 successor rows at once 0.90, 64 (8 MiB) 0.26)
_LOWER_WORKING_SET = 16 << 20
_UPPER_WORKING_SET = 8 << 20


def plan_memory(config: PBVIConfig, shape, n_models: int = 1, sparse_k=(0, 0), limit: int | None = None,
                dense_t: bool = True, working_set: bool | None = None, obs_l: int = 0) -> MemoryPlan:
    """Chunk sizes that keep one call's peak memory under the limit (and, unless the config fixes them, each
    chunk's working set near ``_LOWER_WORKING_SET`` / ``_UPPER_WORKING_SET`` on the CPU), and the estimate.

    shape: (A, S, Z); n_models: models solved at once (a vmapped batch multiplies the memory);
    sparse_k: (kS, kP) of the sparse T, or (0, 0) dense; limit: bytes (default ``config.memory_limit``
    or ``default_memory_limit()``); dense_t: False where T is held as lists only (a ``SparsePOMDP``: no
    (A, S, S) array, blind policies iterated); working_set: cap the open chunks at the working sets (None: on
    the CPU backend); obs_l: L of the inputs' (A, Z, L) observation lists (0: none). Raises
    ``MemoryLimitError`` when even chunks of one do not fit, or when the estimate (with terms no chunk bounds,
    e.g. the policy-graph sweeps over all beliefs) exceeds the limit.
    """
    A, S, Z = (int(x) for x in shape)
    k_s, k_p = (int(x) for x in sparse_k)
    f = jnp.dtype(jnp.result_type(float)).itemsize
    limit = int(limit or config.memory_limit or default_memory_limit())
    budget = limit / max(1, n_models)
    NB, K = config.n_beliefs, config.n_beliefs + A
    fixed, trans = _terms(config, A, S, Z, k_s, k_p, f, 1, 1, 1, dense_t, obs_l)
    persistent = sum(fixed.values())
    avail = budget - persistent

    def need(what):
        return MemoryLimitError(
            f"the solve needs more than the memory limit {_fmt(limit)}"
            + (f" ({_fmt(budget)} per model for {n_models} models)" if n_models > 1 else "")
            + f": {what}; model A={A} S={S} Z={Z}, {NB} beliefs. Persistent per model: "
            + ", ".join(f"{k} {_fmt(v)}" for k, v in fixed.items())
            + ". Lower --belief-points (n_beliefs), use upper='fib' or corners=False, or raise --memory-limit")

    base = max(trans["blind policies (LU)" if dense_t else "blind policies (iterated)"], trans["FIB iteration"],
               trans["policy compaction"])
    delay = _delay_for(config, (A, S, Z), dense_t)
    if delay >= 2:
        n, build, _ = udelay.delayed_bytes(S, A, Z, delay, f)
        if avail < build:
            raise MemoryLimitError(
                f"upper_delay={delay}: the {delay}-step delayed-state table has {n:.3g} values ({_fmt(n * f)}; S="
                f"{S}, (A Z)^{delay} = {(A * Z) ** delay:.3g}); building it needs about {_fmt(build)}, "
                f"{_fmt(max(0, avail))} of the memory limit {_fmt(limit)} left: lower --upper-delay (upper_delay) or "
                "raise --memory-limit")
    if avail < base:
        raise need(f"{_fmt(persistent + base)} before the first iteration")
    per_b = _per_belief(f, A, S, Z, K)
    # an accelerator wants the largest blocks (parallel width, few sequential steps)
    cpu = jax.default_backend() == "cpu" if working_set is None else working_set
    ws_c = max(1, _LOWER_WORKING_SET // per_b) if cpu else NB
    NU = _backed_up(config)
    C = int(min(NU, config.chunk or ws_c, (avail - f * K * S - f * K * A * Z * obs_l) // per_b))
    W = int(min(NB, config.sweep_chunk or NB, max(1, (avail - f * NB * (3 * Z * S + 3 * S)) // (f * S * S))))
    rc = config.resolved(S)
    kA = min(S, rc.anchor_support or S)
    rows_max = max(NU, S if rc.corners else 0) * A * Z
    per_r = _saw_row_bytes(f, NB, kA, A, S, ugrid.grid_size(S, rc.grid) if rc.upper == "sawtooth" and rc.grid else 0)
    R = int(min(rows_max, config.upper_chunk or (max(1, _UPPER_WORKING_SET // per_r) if cpu else rows_max),
                (avail - f * config.n_walkers * A * Z * S * 2) // per_r))
    if C < 1:
        raise need(f"one belief's lower backup needs {_fmt(per_b)}, {_fmt(max(0, avail))} left")
    if config.upper == "sawtooth" and R < 1:
        raise need(f"one successor's sawtooth needs {_fmt(per_r)}, {_fmt(max(0, avail))} left")
    R = max(R, 1)
    cfg = config.replace(chunk=C, sweep_chunk=W, upper_chunk=R)
    fixed, trans = _terms(cfg, A, S, Z, k_s, k_p, f, C, R, W, dense_t, obs_l)
    est = int(n_models * (sum(fixed.values()) + max(trans.values())))
    if est > limit:
        top = max(trans, key=trans.get)
        raise need(f"an estimated {_fmt(est)} ({top} {_fmt(trans[top])} per model, not bounded by chunks)")
    return MemoryPlan(config=cfg, estimate=est, limit=limit, terms={**fixed, **trans})


def _successor_support(inp: SolverInputs):
    """Over models, actions and observations, the most non-zeros of a successor belief b1 = O_z (b0 T_a), and the
    observations possible after such a b1 and one action, the 90th percentile over (b1, action) (host): (int, int).
    Tag: 29 and 2 (a b1 after "same" does not know the robot's cell: 25 observations possible after it)."""
    O = np.asarray(inp.O)
    A, S, Z = O.shape[-3:]
    b0 = np.asarray(inp.b0).reshape(-1, S)
    O = O.reshape(-1, A, S, Z)
    lists = ((np.asarray(inp.succ_idx).reshape(-1, A, S, np.shape(inp.succ_idx)[-1]),
              np.asarray(inp.succ_val).reshape(-1, A, S, np.shape(inp.succ_val)[-1])) if inp.sparse else None)

    def pred(i, b):  # (N, S) -> (N, A, S)
        if lists is None:
            return np.einsum("ns,ast->nat", b, np.asarray(inp.T).reshape(-1, A, S, S)[i])
        si, sv = lists[0][i], lists[1][i]
        out = np.zeros((b.shape[0], A, S))
        for a in range(A):
            w = (b[:, :, None] * sv[a][None]).reshape(b.shape[0], -1)
            np.add.at(out[:, a], (slice(None), si[a].reshape(-1)), w)
        return out

    best, obs = 0, 0
    for i in range(b0.shape[0]):
        tau = pred(i, b0[i][None])[0][:, :, None] * O[i]  # (A, S', Z)
        best = max(best, int(np.max(np.sum(tau > 0, axis=1))))
        pz = np.sum(tau, axis=1)  # (A, Z)
        b1 = np.moveaxis(tau, 1, -1)[pz > 0] / pz[pz > 0][:, None]  # (N1, S)
        p2 = np.einsum("nas,asz->naz", pred(i, b1), O[i])  # (N1, A, Z)
        obs = max(obs, int(np.ceil(np.quantile(np.sum(p2 > 0, axis=-1), 0.9))))
    return best, obs


def plan_inputs(config: PBVIConfig, inp: SolverInputs, n_models: int = 1) -> MemoryPlan:
    """``plan_memory`` for the shapes (dense or sparse) of ``solver_inputs``; with ``expansion="trials"`` an "auto"
    ``anchor_support`` of a model of more than 256 states becomes the power of two at or above the non-zeros of
    b0's successor beliefs (``_successor_support``), between 64 and 256: RockSample(5,7) 128, (7,8) 256; Tag 64
    (at 256, 2.2 s an iteration instead of 0.74: after the first observation its beliefs have at most 30
    non-zeros)."""
    S = int(np.shape(inp.O)[-2])
    if config.expansion == "trials" and config.anchor_support == "auto" and S > 256:
        nnz = _successor_support(inp)[0]
        config = config.replace(anchor_support=int(min(256, max(64, 1 << max(0, nnz - 1).bit_length()))))
    if config.expansion == "trials" and config.upper_obs == "auto":
        Z = int(np.shape(inp.O)[-1])
        config = config.replace(upper_obs=int(min(Z, 2 * _successor_support(inp)[1])))
    sparse_k = (inp.succ_idx.shape[-1], inp.pred_idx.shape[-1]) if inp.sparse else (0, 0)
    return plan_memory(config, np.shape(inp.O)[-3:], n_models, sparse_k, dense_t=inp.T is not None,
                       obs_l=0 if inp.obs_state is None else int(np.shape(inp.obs_state)[-1]))


# --------------------------------------------------------------------------- anytime solving


def _round_up(x: float, dtype) -> np.ndarray:
    """x in ``dtype``, rounded up where the cast rounds down (an upper bound stays one)."""
    y = np.asarray(x, dtype)
    return np.nextafter(y, np.asarray(np.inf, dtype)) if float(y) < x else y


def search_bound(tb: Tables, pol: Policy, config: PBVIConfig, clock: Callable[[], float] = time.perf_counter,
                 log: Callable[[str], None] | None = None):
    """``config.upper_search``: the best-first tree search below b0 (``tree_upper.search_upper``) on a solve's
    tables (FIB, the ``upper_delay`` vectors; host copies) with its policy's vectors as the lower bound. Returns
    (the policy with upper = min(its upper, the search's root, rounded up to its dtype), ``SearchResult``); the
    policy unchanged and None where ``upper_search`` is 0. One model (no batch axes); a dense T."""
    if not config.upper_search:
        return pol, None
    if tb.inp.T is None or np.ndim(tb.inp.T) != 3:
        raise ValueError("PBVIConfig.upper_search needs one model with a dense T (this one has "
                         + ("successor lists only)" if tb.inp.T is None else f"T of shape {np.shape(tb.inp.T)})"))
    tabs = [tuple(np.asarray(w) for w in W) for W in (tb.W, tb.W3, tb.W4) if W is not None]
    valid = np.asarray(pol.valid)
    res = tree_upper.search_upper(np.asarray(tb.inp.T), np.asarray(tb.inp.O), np.asarray(tb.r),
                                  float(tb.inp.gamma), np.asarray(tb.inp.b0), np.asarray(tb.Qf), tabs,
                                  np.asarray(pol.alphas)[valid], max_nodes=int(config.upper_search),
                                  time_limit=config.upper_search_time, clock=clock, log=log)
    dt = np.asarray(pol.upper).dtype
    up = jnp.minimum(pol.upper, jnp.asarray(_round_up(res.upper, dt)))
    return pol.replace(upper=up, converged=_converged(pol.lower, up, config)), res


class AnytimeInfo(NamedTuple):
    """What ``solve_anytime`` did, in seconds of its clock: compile_s (the first compiles, the initial bounds:
    blind policies and FIB, and the first timing of ``finish``), solve_s (the iterations and the final
    ``finish``: compile_s + solve_s is the whole call), finish_s (the last ``finish`` alone), the belief
    capacity at the end, how often it grew, the memory plan of the last capacity; search: the upper search's
    ``tree_upper.SearchResult`` (``config.upper_search``; after the limit) or None."""

    compile_s: float
    solve_s: float
    n_beliefs: int
    grown: int
    plan: MemoryPlan
    finish_s: float = 0.0
    search: Any = None


def grow_state(st: PBVIState, n_beliefs: int) -> PBVIState:
    """The state with its belief capacity raised to ``n_beliefs`` (new slots empty; successor indices of the
    blind vectors moved past the new slots). Host or device arrays, one model."""
    NB = st.beliefs.shape[0]
    extra = n_beliefs - NB
    if extra < 0:
        raise ValueError(f"grow_state: {n_beliefs} < current capacity {NB}")

    def pad(x, value=0):
        return jnp.concatenate([x, jnp.full((extra,) + x.shape[1:], value, x.dtype)])

    succ = jnp.where(st.successors >= NB, st.successors + extra, st.successors)
    return st.replace(beliefs=pad(st.beliefs), belief_valid=pad(st.belief_valid, False), alphas=pad(st.alphas),
                      actions=pad(st.actions), successors=pad(succ), upper_points=pad(st.upper_points))


@functools.lru_cache(maxsize=None)
def _anytime_fns(config: PBVIConfig):
    prep = solver_jit(functools.partial(prepare, config=config))
    ini = solver_jit(functools.partial(init, config=config))
    fin = solver_jit(functools.partial(finish, config=config))

    def chunk(tb, st, it_limit):
        st = run(tb, st, config, it_limit, stall=False)
        return st, is_finished(st, config, stall=False)

    return prep, ini, solver_jit(chunk), fin


def _compile_beside(config: PBVIConfig, tb: Tables, shapes, clock):
    """Compile ``solve_anytime``'s loop chunk and ``finish`` for a state of ``shapes`` in a thread (XLA compiles
    outside the GIL): (thread, box); box gets "fns" (chunk, finish) and "seconds", or "error". Not a daemon: a
    compile still running when the solve returns is joined at interpreter exit (a daemon thread inside XLA
    aborted the process at exit)."""
    import threading

    box: dict = {}

    def work():
        t = clock()
        try:
            _, _, chunk, fin = _anytime_fns(config)
            box["fns"] = (chunk.lower(tb, shapes, jnp.int32(1)).compile(), fin.lower(tb, shapes).compile())
        except Exception as e:  # noqa: BLE001 - raised in the solve's thread
            box["error"] = e
        box["seconds"] = clock() - t

    thread = threading.Thread(target=work, name="pbvi-grow-compile", daemon=False)
    thread.start()
    return thread, box


def solve_anytime(inp: SolverInputs, config: PBVIConfig, key, time_limit: float, grow: bool = True,
                  max_beliefs: int | None = None, log: Callable[[str], None] | None = None,
                  clock: Callable[[], float] = time.perf_counter):
    """Iterate until converged, ``max_iter`` or the deadline ``time_limit`` seconds after the call (compiles,
    initial bounds and the final ``finish`` included; at least one iteration, so a compile longer than the
    limit overruns it by that iteration and ``finish``). No stall stop: when the belief set is full and the
    time left allows a compile and ~8 iterations, its capacity doubles (``grow``; up to ``max_beliefs`` and what
    the memory limit allows): the new shape compiles in a thread beside the iterations (through the persistent
    cache where enabled; a compile still running at the deadline is not waited for: the process joins it at
    exit) and the solve continues from its state once it is ready. Chunks of iterations last about a second,
    so the time per iteration is re-measured as the set grows; a chunk is sized to end, with the time ``finish``
    takes (timed once after the first compile on the initial state, same shapes, and scaled by the squared
    vector count after a growth), before the deadline. ``clock``: seconds (``time.perf_counter``; e.g.
    ``time.process_time`` for a CPU-time limit). Returns (policy, ``AnytimeInfo``)."""
    tc = clock()
    deadline = tc + float(time_limit)
    plan = plan_inputs(config, inp, 1)
    cfg = plan.config
    prep, ini, chunk, fin = _anytime_fns(cfg)
    tb = jax.block_until_ready(prep(inp))
    st = jax.block_until_ready(ini(tb, key))  # else finish's timing below waits for init (its lookahead) and counts it
    tl = clock()
    chunk_c = chunk.lower(tb, st, jnp.int32(1)).compile()
    fin_c = fin.lower(tb, st).compile()  # ahead of time: compiling it after the last chunk overran the limit
    last_compile = clock() - tl
    tf = clock()
    jax.block_until_ready(fin_c(tb, st))  # same shapes as at the end: what to keep free for it
    finish_est = clock() - tf
    compile_s = clock() - tc
    t0 = clock()
    it, n, grown, told, pending = 0, 1, 0, False, None
    while it < cfg.max_iter:
        if pending is not None and not pending[0].is_alive():  # the grown shape is compiled: continue in it
            _, box, new_plan = pending
            pending = None
            if "error" in box:
                raise box["error"]
            k_old = st.beliefs.shape[0] + tb.r.shape[0]
            cfg, plan = new_plan.config, new_plan
            chunk_c, fin_c = box["fns"]
            st = grow_state(st, cfg.n_beliefs)
            last_compile = box["seconds"]
            finish_est *= ((cfg.n_beliefs + tb.r.shape[0]) / k_old) ** 2  # duplicate detection: O(K^2 S) at most
            grown += 1
            n = 1  # re-measure the time per iteration at the new size
            if log:
                log(f"belief set grown to {cfg.n_beliefs} (compiled beside the solve in {last_compile:.1f} s)")
        ts = clock()
        st, fin_ = chunk_c(tb, st, jnp.int32(it + n))
        fin_ = bool(fin_)
        done_it = max(1, int(st.iteration) - it)
        dt_it = max((clock() - ts) / done_it, 1e-9)
        it = int(st.iteration)
        left = deadline - clock() - finish_est
        if fin_ or left <= dt_it:
            break
        NB = st.beliefs.shape[0]
        full = (grow and pending is None and int(st.n_filled) >= NB
                and (max_beliefs is None or 2 * NB <= max_beliefs))
        if full and not left > 1.5 * last_compile + 20 * dt_it:  # room to compile and ~8 iterations at 2x
            if log and not told:
                log(f"belief set full at {NB}: not grown ({left:.0f} s left, a compile took {last_compile:.0f} s)")
            told = True
        elif full and not told:
            try:
                new_plan = plan_inputs(cfg.replace(n_beliefs=2 * NB, chunk=config.chunk, upper_chunk=config.upper_chunk,
                                             sweep_chunk=config.sweep_chunk), inp, 1)
            except MemoryLimitError:
                new_plan, told = None, True
            if new_plan is not None:  # compile the grown shape in a thread; iterate at this size meanwhile
                shapes = jax.eval_shape(functools.partial(grow_state, n_beliefs=2 * NB), st)
                pending = (*_compile_beside(new_plan.config, tb, shapes, clock), new_plan)
                if log:
                    log(f"belief set full at {NB}: compiling {2 * NB} beside the solve")
        n = int(max(1, min(left / dt_it * 0.95, max(1.0, 1.0 / dt_it), cfg.max_iter - it)))
    tf = clock()
    pol = jax.block_until_ready(fin_c(tb, st))
    tend = clock()
    pol, res = search_bound(tb, pol, config, clock=clock, log=log)  # after the limit: not counted in it
    return pol, AnytimeInfo(compile_s=compile_s, solve_s=tend - t0, n_beliefs=cfg.n_beliefs, grown=grown, plan=plan,
                            finish_s=tend - tf, search=res)


# --------------------------------------------------------------------------- public API


def check_solvable(model: POMDP | SparsePOMDP, source: str | None = None):
    """``models.pomdp.check`` plus gamma < 1; ``ModelError`` naming ``source`` otherwise."""
    check(model, source=source)
    g = float(np.asarray(model.gamma))
    if not g < 1.0:
        raise ModelError([Problem("gamma", "", f"discount is {g:g}; the point-based solver needs gamma < 1")],
                         source or model.name or None)


def check_batch(models: POMDP, what: str = "solve_pomdp_batch"):
    """``check_solvable`` on every model of a stacked batch with one leading axis."""
    if not isinstance(models, (POMDP, SparsePOMDP)) or len(models.batch_shape) != 1:
        raise ValueError(f"{what}: expected a POMDP batch with one leading axis, "
                         f"got batch shape {getattr(models, 'batch_shape', None)}")
    host = jax.tree_util.tree_map(np.asarray, models)
    for i in range(models.batch_shape[0]):
        check_solvable(jax.tree_util.tree_map(lambda x, i=i: x[i], host),
                       source=f"{models.name or 'model'} (batch index {i})")


def solve_pomdp(model: POMDP | SparsePOMDP, config: PBVIConfig | None = None, key=None, time_limit: float | None = None) -> Policy:
    """Solve one POMDP: a ``Policy`` with its lower and upper bound at ``b0``.

    The model is validated first (``models.pomdp.check``; ``ModelError`` on wrong shapes,
    non-stochastic rows or ``gamma >= 1``); ``MemoryLimitError`` when it cannot fit
    ``config.memory_limit``. ``key`` (default ``PRNGKey(0)``) drives expansion.
    ``time_limit`` (wall seconds of the whole solve, compilation included): ``solve_anytime`` (no stall
    stop, the belief set grows when full) until it is spent (at least one iteration).
    """
    config = config or PBVIConfig()
    if not isinstance(model, (POMDP, SparsePOMDP)):
        raise TypeError(f"solve_pomdp: expected a POMDP or SparsePOMDP, got {type(model).__name__}")
    if model.batch_shape:
        raise ValueError(f"solve_pomdp: model has batch shape {model.batch_shape}; use solve_pomdp_batch")
    check_solvable(model)
    key = jax.random.PRNGKey(0) if key is None else key
    inp = solver_inputs(model, config)
    if time_limit is not None:
        if not time_limit > 0:
            raise ValueError(f"solve_pomdp: time_limit={time_limit} (expected a positive number of seconds)")
        pol, _ = solve_anytime(inp, config, key, float(time_limit))
    elif config.upper_search:
        pol, _ = solve_searched(inp, plan_inputs(config, inp, 1).config, key)
    else:
        pol = batch_solver(plan_inputs(config, inp, 1).config, None)(inp, key)
    return pol.replace(action_names=tuple(model.actions))


def solve_pomdp_batch(models: POMDP, config: PBVIConfig | None = None, key=None) -> Policy:
    """Solve a stacked batch of POMDPs (leading axis N) in one jitted vmap.

    Model i uses ``jax.random.split(key, N)[i]``, so its result equals
    ``solve_pomdp(model_i, config, that key)`` up to float rounding.
    """
    config = config or PBVIConfig()
    if config.upper_search:
        raise ValueError(f"solve_pomdp_batch: PBVIConfig.upper_search={config.upper_search} is a host search of one "
                         "model's tree: use solve_pomdp (or fabric-solve) per model")
    check_batch(models)
    n = models.batch_shape[0]
    key = jax.random.PRNGKey(0) if key is None else key
    inp = solver_inputs(models, config)
    pol = batch_solver(plan_inputs(config, inp, n).config)(inp, jax.random.split(key, n))
    return pol.replace(action_names=tuple(models.actions))
