"""Closed-loop evaluation of ABPS and its baselines on task sequences with changing humans (issue 6, items 3-5).

``evaluate(key, library, perf, obs, types, type_names, scenario_cfg, methods, n_seeds, sim_scenario)``
runs, for every (method, seed), a *session* of ``scenario_cfg.n_tasks`` tasks as one jitted
program (``vmap`` over the (method, seed) grid, ``lax.scan`` over tasks):

1. at each task the method picks a library policy from the type belief (after the
   belief forgets toward uniform by the hazard ``h``: beta <- (1 - h) beta + h / n);
2. the task is simulated with ``sim.rollout.run_task`` against the session's human of that
   task; the human's history (tasks handled, robot interferences) is carried across tasks
   and reset when a new human arrives;
3. the type belief is updated (log space, ``type_belief_update``) from every step's
   observation code (6-bit or 9-bit, whichever alphabet ``obs`` was fitted on).

Common random numbers: the task ``t`` of seed ``s`` uses the same simulation key for every
method, so the methods differ only by their choices. All sessions (every method, and the
oracle table's fixed-policy sessions) are rows of one jitted program, padded to one row count
for the method and common-random-number sessions (the three scenario kinds and any method
subset share that compile) and run at their own count for the oracle table's sessions.

Scenarios (``EvalScenario.kind``):

- ``"known"``: the model's types (``types``), a new one every ``switch_every`` tasks, in a
  random order (each next type drawn uniformly among the *other* types) or a given order
  (type ids or names, cycled);
- ``"unknown"``: humans drawn from the interior of trait space (Beta(a, b) per trait, as
  ``sample_types``), a new one
  every ``switch_every`` tasks; they are not in the model (true_type = -1);
- ``"drift"``: one human per segment whose nominal traits move linearly from
  ``drift_start`` to ``drift_end`` over the segment (default: expertise 0.1 -> 0.9,
  stamina 0.9 -> 0.1; the responsive fatigue of the human model comes on top).

Methods: ``selection.METHODS`` ("ei", "pi", "greedy", "ucb", "thompson", "random", "fixed",
"oracle") and ``"reactive"`` (the library's ``reactive`` entry, always). ``"fixed"`` is the
best single fixed policy by the performance model's mean over types. ``"oracle"`` picks the
best library policy for the human of the task: for known types argmax_pi mu[tau*, pi] (the
performance model, ``oracle="model"``), otherwise (unknown, drift, or ``oracle="rollouts"``)
argmax of the *oracle table*: every policy's mean utility against that human, estimated from
``oracle_reps`` fixed-policy sessions per policy against the same humans with independent
keys (so the human's history under that policy is included and the oracle does not see
the evaluated seed's outcomes), averaged over the human's segment (a fixed human) or over a
window of ``+-drift_window`` tasks of the segment (drift).

With ``oracle="realised"`` (the default) the oracle is the *realised best library policy per
human*: every library policy is run as a fixed-policy session on the evaluated seed's own keys
(common random numbers), and the oracle picks, for each human (segment of ``switch_every``
tasks), the policy whose realised mean utility over that
segment was highest. Its realised utility on a task is that fixed session's, so a method that
picks the same policy gets the same outcome and regret 0. A drifting human's oracle ranks by
the realised means over ``+-drift_window`` tasks of the segment instead (the best policy moves
with the drift; an adaptive method can still beat it on a task).

Regret: ``regret`` = the oracle method's realised utility on the same (seed, task) minus
the utility obtained (direct rollouts, common random numbers); with the realised oracle its
mean over a human's segment is >= 0 for every method that keeps one policy per segment (and
in expectation for the others). ``regret_model`` = the expected regret max_pi m[pi] - m[chosen]
with m = the performance model's row of the true type (known types), or the independent-key
oracle table row (humans outside the model): the regret the model believes in.

The log also keeps, per task, the selection's score of every library policy (``scores``,
the heuristic's value that the pick is the argmax of) and the type belief after the task.

Within-task switching (item 4, ``within_task=True``): a task is run subtask by subtask
(``run_task`` with a one-subtask task config, the human's history and the discount carried
across subtasks exactly); after each subtask the belief folds in that subtask's steps and
the belief-driven deterministic methods (ei, pi, greedy, ucb) may change the policy for the
next subtask when the best score beats the current policy's by more than ``switch_margin``.
``segmented=True`` without ``within_task`` runs the same subtask-by-subtask engine without
switching: the control against which within-task switching is measured. The segmented
engine caps the steps of each subtask at ``subtask_max_steps`` (a subtask not finished by
then counts as failed) instead of the whole task's ``max_steps``; it resets the reactive
controller's "last subtask failed" trigger at each subtask.

``short_term(key, library, types, type_names, n_tasks, n_seeds, sim_scenario)`` is the
short-term adaptation table: the base A-POMDP ("proactive"), the reactive baseline and
no robot ("alone") against every type.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from fabric_jax import jitcache, vocab
from fabric_jax.abps.library import Library, _key_seed, check_library
from fabric_jax.abps.observation_model import ObservationModel, check_models
from fabric_jax.abps.performance import PerformanceModel
from fabric_jax.abps.selection import METHODS, SelectionConfig, policy_scores
from fabric_jax.abps.tables import EVALUATION_COLUMNS, SHORT_TERM_COLUMNS
from fabric_jax.abps.type_belief import apply_hazard, type_belief_update, uniform_log_belief
from fabric_jax.humans import spec as hspec
from fabric_jax.humans.model import HumanState, HumanType, TableType, initial_state, next_task
from fabric_jax.sim import controllers as ctl
from fabric_jax.sim.event import EventParams, default_event_params
from fabric_jax.sim.rollout import Scenario, n_humans, rollout_pairs, run_task
from fabric_jax.struct import take

__all__ = ["EvalScenario", "EvalError", "EvalLog", "EVAL_METHODS", "ORACLES", "evaluate", "evaluate_log", "short_term",
           "recovery_curve", "tasks_to_within", "session_humans"]

EVAL_METHODS = METHODS + ("reactive",)
SWITCHING_METHODS = ("ei", "pi", "greedy", "ucb")  # re-select within a task (deterministic, belief-driven)
KINDS = ("known", "unknown", "drift")
ORACLES = ("realised", "model", "rollouts")

_GA = int(vocab.HumanAction.graspAttempt)
_SUCCESS = int(vocab.HumanMdpState.GlobalSuccess)
_FAIL = int(vocab.HumanMdpState.GlobalFail)


class EvalError(ValueError):
    """An evaluation's inputs are invalid; the message names the argument/field and value."""


@dataclasses.dataclass(frozen=True)
class EvalScenario:
    """A session scenario and the selection settings (static, hashable).

    kind: "known" | "unknown" | "drift"; n_tasks: tasks per session; switch_every: tasks per
    human (a new human at task 0 and every switch_every tasks; None = one human per session);
    order: "random" or a tuple of type ids / names (known types; cycled);
    hazard: belief forgetting per task in [0, 1]; ucb_c, pi_margin: see ``SelectionConfig``;
    within_task: re-select at subtask boundaries; segmented: run tasks subtask by subtask
    (implied by within_task); switch_margin: score margin for a within-task change;
    subtask_max_steps: step cap of one subtask in the segmented engine;
    unknown_distribution, unknown_a, unknown_b: trait sampling of unknown humans
    (``sample_types``); drift_start, drift_end: traits (4,) at a drifting segment's first / last
    task; oracle: "realised" (the realised best library policy per human under common random
    numbers, every kind) | "model" | "rollouts" (how the oracle ranks policies for known types);
    oracle_reps: fixed-policy sessions per (seed, policy) for the oracle table;
    drift_window: half-width (tasks) of the oracle table's smoothing under drift.
    """

    kind: str = "known"
    n_tasks: int = 30
    switch_every: int | None = 10
    order: Any = "random"
    hazard: float = 0.1
    ucb_c: float = 1.0
    pi_margin: float = 0.25
    within_task: bool = False
    segmented: bool = False
    switch_margin: float = 0.0
    subtask_max_steps: int = 16
    unknown_distribution: str = "beta"
    unknown_a: float = 2.0
    unknown_b: float = 2.0
    drift_start: tuple = (0.1, 0.9, 0.5, 0.5)
    drift_end: tuple = (0.9, 0.1, 0.5, 0.5)
    oracle: str = "realised"
    oracle_reps: int = 4
    drift_window: int = 2

    def __post_init__(self):
        self.validate()

    @property
    def segment_length(self) -> int:
        return self.n_tasks if self.switch_every is None else int(self.switch_every)

    def validate(self):
        def bad(field, msg):
            raise EvalError(f"EvalScenario: field '{field}': {msg}")

        if self.kind not in KINDS:
            bad("kind", f"unknown {self.kind!r} (expected one of {KINDS})")
        for f in ("n_tasks", "subtask_max_steps", "oracle_reps"):
            v = getattr(self, f)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                bad(f, f"must be a positive integer, got {v!r}")
        if self.switch_every is not None and (not isinstance(self.switch_every, (int, np.integer))
                                              or isinstance(self.switch_every, bool) or self.switch_every < 1):
            bad("switch_every", f"must be a positive integer or None, got {self.switch_every!r}")
        if not isinstance(self.drift_window, (int, np.integer)) or self.drift_window < 0:
            bad("drift_window", f"must be an integer >= 0, got {self.drift_window!r}")
        if not (np.isfinite(self.hazard) and 0.0 <= self.hazard <= 1.0):
            bad("hazard", f"must be in [0, 1], got {self.hazard!r}")
        for f in ("ucb_c", "switch_margin"):
            if not np.isfinite(getattr(self, f)):
                bad(f, f"must be finite, got {getattr(self, f)!r}")
        if not (0.0 <= self.pi_margin <= 1.0):
            bad("pi_margin", f"must be in [0, 1], got {self.pi_margin!r}")
        if self.oracle not in ORACLES:
            bad("oracle", f"unknown {self.oracle!r} (expected one of {ORACLES})")
        if isinstance(self.order, str):
            if self.order != "random":
                bad("order", f"must be 'random' or a tuple of type ids/names, got {self.order!r}")
        elif not isinstance(self.order, tuple) or len(self.order) == 0:
            bad("order", f"must be 'random' or a non-empty tuple, got {self.order!r}")
        for f in ("drift_start", "drift_end"):
            v = np.asarray(getattr(self, f), np.float64)
            if v.shape != (len(hspec.TRAITS),) or not np.all((v >= 0) & (v <= 1)):
                bad(f, f"must be {len(hspec.TRAITS)} traits in [0, 1], got {getattr(self, f)!r}")
        if self.unknown_distribution not in ("beta", "uniform"):
            bad("unknown_distribution", f"unknown {self.unknown_distribution!r} (expected 'beta' or 'uniform')")
        if not (self.unknown_a > 0 and self.unknown_b > 0):
            bad("unknown_a", f"beta parameters must be > 0, got a={self.unknown_a!r}, b={self.unknown_b!r}")

    def replace(self, **kw) -> "EvalScenario":
        return dataclasses.replace(self, **kw)


class EvalLog(NamedTuple):
    """Per (method, seed, task), leading axes (n_methods, n_seeds, n_tasks)."""

    policy: Any  # int32: policy at the task start
    policy_changed: Any  # bool: differs from the previous task's last policy, or changed within the task
    n_within_switches: Any  # int32: policy changes at subtask boundaries
    utility: Any
    task_success: Any
    success_rate: Any
    human_success_rate: Any
    human_contribution: Any
    efficiency: Any
    warnings: Any
    duration: Any
    n_steps: Any
    belief: Any  # (n_types,) type belief after the task's update
    belief_recovered: Any  # bool: the belief update had to recover from a collapse
    scores: Any  # (n_policies,) float32: the selection's score of every library policy at the task start


class _Static(NamedTuple):
    methods: tuple
    segmented: bool
    within: bool
    code_field: str
    sim_sc: Scenario
    seg_sc: Scenario | None


class _Dyn(NamedTuple):
    hazard: Any
    switch_margin: Any
    sel: SelectionConfig
    reactive: Any


# --------------------------------------------------------------------------- humans of a session


def session_humans(key, types, cfg: EvalScenario, n_seeds: int, type_names: Sequence[str] = ()):
    """The humans of every (seed, task) of a scenario.

    Returns (humans: traits (n_seeds, n_tasks, 4) or a TableType with those leading axes,
    true_type (n_seeds, n_tasks) int32 (-1 outside the model), switch (n_seeds, n_tasks) bool,
    position (n_seeds, n_tasks) int32 tasks since the human arrived, names (n_seeds, n_tasks) object).
    """
    n, L = cfg.n_tasks, cfg.segment_length
    pos = np.tile(np.arange(n) % L, (n_seeds, 1)).astype(np.int32)
    seg = np.tile(np.arange(n) // L, (n_seeds, 1))
    n_seg = int(seg.max()) + 1
    switch = pos == 0
    if cfg.kind == "known":
        n_t = n_humans(types)
        if cfg.order == "random":
            rng = np.random.default_rng(_key_seed(key))
            ids = np.zeros((n_seeds, n_seg), np.int64)
            ids[:, 0] = rng.integers(n_t, size=n_seeds)
            for j in range(1, n_seg):
                step = rng.integers(1, n_t, size=n_seeds) if n_t > 1 else np.zeros(n_seeds, int)
                ids[:, j] = (ids[:, j - 1] + step) % n_t
        else:
            order = []
            for i, o in enumerate(cfg.order):
                if isinstance(o, str):
                    if o not in tuple(type_names):
                        raise EvalError(f"EvalScenario: field 'order[{i}]': unknown type name {o!r} "
                                        f"(types: {list(type_names)})")
                    order.append(list(type_names).index(o))
                else:
                    if not (isinstance(o, (int, np.integer)) and 0 <= o < n_t):
                        raise EvalError(f"EvalScenario: field 'order[{i}]': type id {o!r} outside 0..{n_t - 1}")
                    order.append(int(o))
            ids = np.tile(np.asarray(order)[np.arange(n_seg) % len(order)], (n_seeds, 1))
        tt = np.take_along_axis(ids, seg, 1).astype(np.int32)
        if isinstance(types, TableType):
            humans = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[tt], types)
        else:
            humans = jnp.asarray(np.asarray(_traits(types), np.float32)[tt])
        names = np.asarray(type_names, object)[tt] if len(type_names) == n_t else tt.astype(str).astype(object)
        return humans, tt, switch, pos, names
    if cfg.kind == "unknown":
        # the distribution of ``sample_types``, drawn on the host (no jax.random.beta compile)
        rng = np.random.default_rng(_key_seed(key))
        shape = (n_seeds, n_seg, len(hspec.TRAITS))
        tr = (rng.beta(cfg.unknown_a, cfg.unknown_b, shape) if cfg.unknown_distribution == "beta"
              else rng.uniform(0.0, 1.0, shape)).astype(np.float32)
        humans = jnp.asarray(np.take_along_axis(tr, seg[..., None], 1))
        names = np.asarray([[f"unknown/{j}" for j in row] for row in seg], object)
    else:  # drift
        a, b = np.asarray(cfg.drift_start, np.float32), np.asarray(cfg.drift_end, np.float32)
        frac = pos / max(L - 1, 1)
        humans = jnp.asarray(a + (b - a) * frac[..., None], jnp.float32)
        names = np.full((n_seeds, n), "drift", object)
    return humans, np.full((n_seeds, n), -1, np.int32), switch, pos, names


def _traits(types):
    if isinstance(types, HumanType):
        return types.traits
    return types


# --------------------------------------------------------------------------- the closed loop


def _event_params(sim_scenario, event_params):
    if event_params is not None:
        return event_params
    return default_event_params(timeout=sim_scenario.task_config.same_action_timeout)


def _scores(name, key, belief, pm, orow, dyn: _Dyn):
    if name == "oracle":
        return jnp.asarray(orow, jnp.float32)
    if name == "reactive":
        return jax.nn.one_hot(dyn.reactive, pm.n_policies, dtype=jnp.float32)
    return policy_scores(name, key, belief, pm, 0, dyn.sel)


def _all_scores(method_idx, methods, key, belief, pm, orow, dyn):
    branches = [lambda k, b, o, n=n: _scores(n, k, b, pm, o, dyn) for n in methods]
    return jax.lax.switch(method_idx, branches, key, belief, orow)


def _take(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _whole_task(k_run, rps, pol, human, hist, ev, st: _Static, obs, lb):
    hist, steps, tl = run_task(k_run, _take(rps, pol), human, hist, ev, st.sim_sc, 0)
    lb, info = type_belief_update(obs, lb, pol, getattr(steps, st.code_field), steps.valid, 0.0)
    m = dict(utility=tl.utility, task_success=tl.task_success, success_rate=tl.success_rate,
             human_success_rate=tl.human_success_rate, human_contribution=tl.human_contribution,
             efficiency=tl.efficiency, warnings=tl.warnings, duration=tl.duration, n_steps=tl.n_steps)
    return hist, lb, pol, jnp.int32(0), info.recovered, m


class _SegmentCarry(NamedTuple):
    """The scan state of a task run subtask by subtask (one segment per subtask)."""

    lb: Any            # (n_types,) log type belief
    pol: Any           # () int32 current policy
    interfered: Any    # () bool: the robot grasped in an earlier segment
    n_succ: Any        # () int32 subtasks succeeded
    n_fail: Any        # () int32 subtasks failed
    n_sub: Any         # () int32 subtasks ended
    done: Any          # () bool: the task reached success, failure or its last subtask
    utility: Any       # () float32 discounted team utility so far
    disc: Any          # () float32 discount at the next segment's first step
    warnings: Any      # () int32
    duration: Any      # () float32 s
    n_steps: Any       # () int32 decision steps
    h_succ: Any        # () int32 subtasks the human placed
    h_att: Any         # () int32 human grasp attempts that resolved
    n_switch: Any      # () int32 policy changes within the task
    recovered: Any     # () bool: the type belief needed a recovery


def _segmented_task(k_run, rps, pol0, human, hist0: HumanState, ev, st: _Static, obs, lb0, pm, method_idx,
                    k_sel, orow, dyn: _Dyn):
    cfg = st.sim_sc.task_config
    gamma = st.sim_sc.gamma
    switchable = jnp.asarray([n in SWITCHING_METHODS for n in st.methods])[method_idx] & st.within

    def seg(c, xs):
        k, ks = xs
        hs = HumanState(s=hist0.s, k_t=hist0.k_t, n_r=hist0.n_r, interfered=c.interfered,
                        n_fail=jnp.zeros_like(hist0.n_fail), t=jnp.zeros_like(hist0.t))
        h2, steps, tl = run_task(k, _take(rps, c.pol), human, hs, ev, st.seg_sc, 0)
        live = ~c.done
        succ = tl.task_success & live
        ended = live  # a live segment always ends its subtask (a truncated one counts as failed)
        n_succ = c.n_succ + succ
        n_fail = c.n_fail + (ended & ~succ)
        n_sub = c.n_sub + ended
        done = c.done | (n_succ >= cfg.global_success) | (n_fail >= cfg.global_fail) | (n_sub >= cfg.n_subtasks)
        valid = steps.valid & live
        h_att = (valid & (steps.human_action == _GA)
                 & (((steps.human_state == _SUCCESS) & (steps.robot_action != ctl.GRASP))
                    | (steps.human_state == _FAIL))).sum()
        lb, info = type_belief_update(obs, c.lb, c.pol, getattr(steps, st.code_field), valid, 0.0)
        # re-select for the next subtask
        s = _all_scores(method_idx, st.methods, ks, jnp.exp(lb), pm, orow, dyn)
        best = jnp.argmax(s).astype(jnp.int32)
        change = switchable & ~done & (best != c.pol) & (s[best] > s[c.pol] + dyn.switch_margin)
        new = _SegmentCarry(
            lb=lb, pol=jnp.where(change, best, c.pol).astype(jnp.int32),
            interfered=c.interfered | (live & ((h2.n_r - hist0.n_r) > 0)),
            n_succ=n_succ, n_fail=n_fail, n_sub=n_sub, done=done,
            utility=c.utility + jnp.where(live, c.disc * tl.utility, 0.0),
            disc=c.disc * jnp.where(live, jnp.float32(gamma) ** tl.n_steps, 1.0),
            warnings=c.warnings + jnp.where(live, tl.warnings, 0),
            duration=c.duration + jnp.where(live, tl.duration, 0.0),
            n_steps=c.n_steps + jnp.where(live, tl.n_steps, 0),
            h_succ=c.h_succ + jnp.where(succ, jnp.round(tl.human_contribution), 0.0).astype(jnp.int32),
            h_att=c.h_att + h_att.astype(jnp.int32),
            n_switch=c.n_switch + change.astype(jnp.int32),
            recovered=c.recovered | (live & info.recovered),
        )
        return new, None

    z = jnp.int32(0)
    init = _SegmentCarry(lb=lb0, pol=jnp.asarray(pol0, jnp.int32), interfered=jnp.bool_(False), n_succ=z, n_fail=z,
                n_sub=z, done=jnp.bool_(False), utility=jnp.float32(0), disc=jnp.float32(1), warnings=z,
                duration=jnp.float32(0), n_steps=z, h_succ=z, h_att=z, n_switch=z, recovered=jnp.bool_(False))
    n = cfg.n_subtasks
    c, _ = jax.lax.scan(seg, init, (jax.random.split(k_run, n), jax.random.split(k_sel, n)))
    hist = next_task(HumanState(s=hist0.s, k_t=hist0.k_t, n_r=hist0.n_r, interfered=c.interfered,
                                n_fail=hist0.n_fail, t=hist0.t))
    n_sub = jnp.maximum(c.n_sub, 1)
    sr = c.n_succ / n_sub
    contrib = c.h_succ / jnp.maximum(c.n_succ, 1)
    m = dict(utility=c.utility, task_success=c.n_succ >= cfg.global_success, success_rate=sr,
             human_success_rate=c.h_succ / jnp.maximum(c.h_att, 1), human_contribution=contrib,
             efficiency=sr * contrib, warnings=c.warnings, duration=c.duration, n_steps=c.n_steps)
    return hist, c.lb, c.pol, c.n_switch, c.recovered, m


def _session(method_idx, seed_key, humans, switch, orow_all, rps, pm, obs, ev, dyn: _Dyn, st: _Static):
    n_tasks = switch.shape[0]
    lb0 = uniform_log_belief(pm.n_types)
    fresh = initial_state()

    def body(c, x):
        lb, hist, prev = c
        t, human, sw, orow = x
        k_task = jax.random.fold_in(seed_key, t)
        k_sel, k_run, k_seg = jax.random.split(k_task, 3)
        k_sel = jax.random.fold_in(k_sel, method_idx)
        hist = jax.tree_util.tree_map(lambda a, b: jnp.where(sw, a, b), fresh, hist)
        lb = apply_hazard(lb, dyn.hazard)
        scores = _all_scores(method_idx, st.methods, k_sel, jnp.exp(lb), pm, orow, dyn)
        pol = jnp.argmax(scores).astype(jnp.int32)
        if st.segmented:
            hist, lb, last, n_sw, rec, m = _segmented_task(k_run, rps, pol, human, hist, ev, st, obs, lb, pm,
                                                           method_idx, jax.random.fold_in(k_seg, method_idx),
                                                           orow, dyn)
        else:
            hist, lb, last, n_sw, rec, m = _whole_task(k_run, rps, pol, human, hist, ev, st, obs, lb)
        out = dict(policy=pol, policy_changed=((pol != prev) & (t > 0)) | (n_sw > 0), n_within_switches=n_sw,
                   belief=jnp.exp(lb), belief_recovered=rec, scores=scores.astype(jnp.float32), **m)
        return (lb, hist, last), out

    xs = (jnp.arange(n_tasks), humans, switch, orow_all)
    _, out = jax.lax.scan(body, (lb0, fresh, jnp.int32(-1)), xs)
    return out


def _rows_impl(method_ids, fixed_pols, seed_idx, keys, humans, switch, orow, rps, pm, obs, ev, dyn, st):
    """One session per row (method, fixed policy, seed, key): fields (n_rows, n_tasks, ...).

    The branch set is always ``EVAL_METHODS`` and rows are data, so one compiled program serves
    every method subset, the evaluation and the oracle table's fixed-policy sessions."""

    def one(mi, fp, si, k):
        d = dyn._replace(sel=dyn.sel._replace(fixed_policy=fp))
        return _session(mi, k, _take(humans, si), switch[si], orow[si], rps, pm, obs, ev, d, st)

    return jax.vmap(one)(method_ids, fixed_pols, seed_idx, keys)


_rows = jitcache.jit(_rows_impl, static_argnames=("st",))  # traced programs cached on disk


def _oracle_from_sessions(u, cfg: EvalScenario):
    """Oracle table (n_seeds, n_tasks, K) from fixed-policy session utilities u (K, n_seeds, reps, n_tasks):
    the mean over reps, then over the human's segment (or +-drift_window tasks of it under drift)."""
    tab = u.mean(2).transpose(1, 2, 0)  # (n_seeds, n_tasks, K)
    n_t = tab.shape[1]
    seg = np.arange(n_t) // cfg.segment_length
    out = np.empty_like(tab)
    for t in range(n_t):
        same = seg == seg[t]
        if cfg.kind == "drift":
            same &= np.abs(np.arange(n_t) - t) <= cfg.drift_window
        out[:, t] = tab[:, same].mean(1)
    return out


# --------------------------------------------------------------------------- checks


def _code_field(obs: ObservationModel) -> str:
    n = obs.n_codes
    if n == 64:
        return "code6"
    if n == 512:
        return "code9"
    raise EvalError(f"evaluate: the observation model has {n} codes; expected 64 (code6) or 512 (code9)")


def _check(library, perf, obs, types, type_names, methods, n_seeds):
    if not isinstance(library, Library):
        raise EvalError(f"evaluate: library must be a Library, got {type(library).__name__}")
    check_library(library)
    try:
        check_models(perf, obs)
    except ValueError as e:
        raise EvalError(f"evaluate: {e}") from None
    if perf.n_policies != library.n_policies:
        raise EvalError(f"evaluate: the performance model has {perf.n_policies} policies, the library "
                        f"{library.n_policies} ({list(library.names)})")
    n_t = n_humans(types if not isinstance(types, HumanType) else types.traits)
    if perf.n_types != n_t:
        raise EvalError(f"evaluate: the performance model has {perf.n_types} types, types has {n_t}")
    if type_names is not None and len(type_names) not in (0, n_t):
        raise EvalError(f"evaluate: type_names has {len(type_names)} names for {n_t} types")
    if not methods:
        raise EvalError("evaluate: no methods given")
    for m in methods:
        if m not in EVAL_METHODS:
            raise EvalError(f"evaluate: unknown method {m!r}; choose from {EVAL_METHODS}")
    if len(set(methods)) != len(methods):
        raise EvalError(f"evaluate: duplicate methods in {list(methods)}")
    if "reactive" in methods and "reactive" not in library.names:
        raise EvalError(f"evaluate: method 'reactive' needs a library entry named 'reactive' "
                        f"(entries: {list(library.names)})")
    if not isinstance(n_seeds, (int, np.integer)) or n_seeds < 1:
        raise EvalError(f"evaluate: n_seeds must be a positive integer, got {n_seeds!r}")


def evaluate_log(key, library: Library, perf: PerformanceModel, obs: ObservationModel, types, type_names,
                 scenario_cfg: EvalScenario, methods: Sequence[str] = EVAL_METHODS, n_seeds: int = 4,
                 sim_scenario: Scenario | None = None, event_params: EventParams | None = None):
    """The raw evaluation: (EvalLog with axes (n_methods, n_seeds, n_tasks), info dict).

    ``methods`` always gains "oracle" (its utilities define the regret); info holds
    methods, true_type / switch / position / type names (n_seeds, n_tasks), the oracle table
    (n_seeds, n_tasks, K) and the index of "fixed"'s policy. See ``evaluate``.
    """
    types = _traits(types) if isinstance(types, HumanType) else types
    type_names = tuple(type_names or ())
    methods = tuple(methods)
    _check(library, perf, obs, types, type_names, methods, n_seeds)
    if not isinstance(scenario_cfg, EvalScenario):
        raise EvalError(f"evaluate: scenario_cfg must be an EvalScenario, got {type(scenario_cfg).__name__}")
    cfg = scenario_cfg
    if cfg.kind == "drift" and isinstance(types, TableType):
        pass  # drift humans are traits whatever the model's types
    run_methods = methods if "oracle" in methods else methods + ("oracle",)
    sim_sc = dataclasses.replace(Scenario() if sim_scenario is None else sim_scenario,
                                 obs_model=library.obs_model, log_steps=True)
    seg_sc = None
    if cfg.segmented or cfg.within_task:
        tc = sim_sc.task_config
        seg_tc = dataclasses.replace(tc, n_subtasks=1, global_success=1, global_fail=1,
                                     colour_order=tc.colour_order[:1], rules=tuple(r[:1] for r in tc.rules))
        seg_sc = dataclasses.replace(sim_sc, task_config=seg_tc, max_steps=int(cfg.subtask_max_steps))
    ev = _event_params(sim_sc, event_params)
    k_h, k_s = jax.random.split(key)
    humans, tt, switch, pos, names = session_humans(k_h, types, cfg, int(n_seeds), type_names)
    mu = np.asarray(perf.mu, np.float64)
    fixed = int(np.argmax(mu.mean(0)))
    react = library.index("reactive") if "reactive" in library.names else 0
    dyn = _Dyn(hazard=jnp.float32(cfg.hazard), switch_margin=jnp.float32(cfg.switch_margin),
               sel=SelectionConfig(fixed_policy=jnp.int32(fixed), true_type=jnp.int32(0),
                                   ucb_c=jnp.float32(cfg.ucb_c), pi_margin=jnp.float32(cfg.pi_margin)),
               reactive=jnp.int32(react))
    st = _Static(methods=EVAL_METHODS, segmented=bool(cfg.segmented or cfg.within_task),
                 within=bool(cfg.within_task), code_field=_code_field(obs), sim_sc=sim_sc, seg_sc=seg_sc)
    S, K, reps = int(n_seeds), library.n_policies, int(cfg.oracle_reps)
    seed_keys = jax.random.split(k_s, S)
    seed_kd = np.asarray(jax.random.key_data(seed_keys))  # (S, 2) uint32: rows picked on the host, no gather compile
    # every call runs blocks of n_rows rows (the method and common-random-number sessions: equal for every kind
    # and method subset; the oracle table's K * S * reps fixed-policy sessions in several blocks, the last one
    # padded): one program to trace, lower and load per process, not one per row count (rows are independent)
    n_rows = max(len(EVAL_METHODS) * S, K * S)
    pm = jax.tree_util.tree_map(jnp.asarray, perf)
    sw = jnp.asarray(switch)

    def run(mids, fps, sids, kd, tab):
        """Sessions of rows (method id, fixed policy, seed index, key data (n, 2) uint32) against the oracle table."""
        n = len(mids)
        n_pad = -(-n // n_rows) * n_rows
        pad = lambda a: np.concatenate([a, np.repeat(a[-1:], n_pad - n, 0)])  # noqa: E731
        mids, fps, sids = (pad(np.asarray(a, np.int32)) for a in (mids, fps, sids))
        kd = pad(np.asarray(kd))
        tab = jnp.asarray(tab, jnp.float32)
        blocks = [_rows(jnp.asarray(mids[i:i + n_rows]), jnp.asarray(fps[i:i + n_rows]),
                        jnp.asarray(sids[i:i + n_rows]), jax.random.wrap_key_data(kd[i:i + n_rows]),
                        humans, sw, tab, library.robot_policies, pm, obs, ev, dyn, st)
                  for i in range(0, n_pad, n_rows)]
        return {k: np.concatenate([np.asarray(b[k]) for b in blocks])[:n] for k in blocks[0]}

    fixed_id = EVAL_METHODS.index("fixed")
    no_tab = np.zeros((S, cfg.n_tasks, K))
    if cfg.kind == "known" and cfg.oracle in ("model", "realised"):
        tab = mu.T[:, tt].transpose(1, 2, 0)  # (n_seeds, n_tasks, K): mu[true_type]
    else:  # fixed-policy sessions against the same humans, independent keys
        p, sd, r = (x.ravel() for x in np.meshgrid(np.arange(K), np.arange(S), np.arange(reps), indexing="ij"))
        keys = jax.vmap(lambda k, i: jax.random.fold_in(k, 10_000 + i))(
            jax.random.wrap_key_data(jnp.asarray(seed_kd[sd])), jnp.asarray(r))
        fix = run(np.full(p.size, fixed_id), p, sd, jax.random.key_data(keys), no_tab)
        tab = _oracle_from_sessions(fix["utility"].astype(np.float64).reshape(K, S, reps, -1), cfg)
    realised = None
    if cfg.oracle == "realised":  # every policy on the evaluated seeds' own keys (common random numbers)
        p, sd = (x.ravel() for x in np.meshgrid(np.arange(K), np.arange(S), indexing="ij"))
        crn = run(np.full(p.size, fixed_id), p, sd, seed_kd[sd], no_tab)
        realised = _oracle_from_sessions(crn["utility"].astype(np.float64).reshape(K, S, 1, -1), cfg)
    mids = np.repeat([EVAL_METHODS.index(m) for m in run_methods], S)
    sids = np.tile(np.arange(S), len(run_methods))
    # only the oracle method reads the table: with the realised oracle it ranks by the realised segment means
    log = run(mids, np.full(mids.size, fixed), sids, seed_kd[sids], tab if realised is None else realised)
    log = {k: v.reshape((len(run_methods), S) + v.shape[1:]) for k, v in log.items()}
    log = EvalLog(**{k: np.asarray(v) for k, v in log.items()})
    info = dict(methods=run_methods, requested=methods, true_type=tt, switch=switch, position=pos,
                type_name=names, oracle_table=tab, realised_table=realised, fixed_policy=fixed,
                reactive_policy=react)
    return log, info


def evaluate(key, library: Library, perf: PerformanceModel, obs: ObservationModel, types, type_names,
             scenario_cfg: EvalScenario, methods: Sequence[str] = EVAL_METHODS, n_seeds: int = 4,
             sim_scenario: Scenario | None = None, event_params: EventParams | None = None) -> pd.DataFrame:
    """Closed-loop evaluation of ``methods`` on one scenario: one row per (method, seed, task).

    key: PRNG key (humans, oracle table and simulation derive from it; reproducible);
    library: the policy library (K entries); perf: P(U | tau, pi) [n_types, K];
    obs: P(code | tau, pi) [K, n_types, 64 or 512]; types: the model's types (traits
    (n_types, 4), ``HumanType`` or stacked ``TableType``), the humans of ``kind="known"``;
    type_names: their names (n_types,); scenario_cfg: ``EvalScenario``;
    methods: subset of ``EVAL_METHODS``; n_seeds: sessions per method;
    sim_scenario: the simulation ``Scenario`` (max_steps, recognition noise, task config...;
    its n_tasks is not used; obs_model is the library's).

    Columns (``tables.EVALUATION_COLUMNS``): scenario, method, seed, task, true_type,
    type_name, policy_id, policy, policy_changed, switch, utility, oracle_utility, regret,
    regret_model, success_rate, task_success, human_success_rate, human_contribution,
    efficiency, warnings, belief_true (the belief on the true type after the task's update;
    NaN when the true type is not in the model), oracle_policy_id (the oracle's pick on that
    (seed, task)), type_belief (n_types,) float32 (the type belief after the task's update) and
    scores (K,) float32 (the selection's score of every library policy; the pick is its argmax).
    """
    log, info = evaluate_log(key, library, perf, obs, types, type_names, scenario_cfg, methods, n_seeds,
                             sim_scenario, event_params)
    return _frame(log, info, library, perf, scenario_cfg)


def _frame(log: EvalLog, info, library, perf, cfg: EvalScenario) -> pd.DataFrame:
    run = info["methods"]
    o = run.index("oracle")
    tt = info["true_type"]
    n_s, n_t = tt.shape
    mu = np.asarray(perf.mu, np.float64)
    tab = info["oracle_table"]
    frames = []
    for m in info["requested"]:
        i = run.index(m)
        pol = log.policy[i].astype(np.int64)
        u = log.utility[i].astype(np.float64)
        ou = log.utility[o].astype(np.float64)
        known = tt >= 0
        ref = np.where(known[..., None], mu.T[:, np.clip(tt, 0, None)].transpose(1, 2, 0), tab)
        rm = ref.max(-1) - np.take_along_axis(ref, pol[..., None], -1)[..., 0]
        bt = np.take_along_axis(log.belief[i], np.clip(tt, 0, None)[..., None], -1)[..., 0]
        cols = dict(
            scenario=np.full(n_s * n_t, cfg.kind, object), method=np.full(n_s * n_t, m, object),
            seed=np.repeat(np.arange(n_s), n_t), task=np.tile(np.arange(n_t), n_s),
            true_type=tt.ravel(), type_name=info["type_name"].ravel(), policy_id=pol.ravel(),
            policy=np.asarray(library.names, object)[pol.ravel()],
            policy_changed=log.policy_changed[i].ravel().astype(bool), switch=info["switch"].ravel().astype(bool),
            utility=u.ravel(), oracle_utility=ou.ravel(), regret=(ou - u).ravel(), regret_model=rm.ravel(),
            success_rate=log.success_rate[i].ravel().astype(np.float64),
            task_success=log.task_success[i].ravel().astype(bool),
            human_success_rate=log.human_success_rate[i].ravel().astype(np.float64),
            human_contribution=log.human_contribution[i].ravel().astype(np.float64),
            efficiency=log.efficiency[i].ravel().astype(np.float64),
            warnings=log.warnings[i].ravel().astype(np.int64),
            belief_true=np.where(known, bt, np.nan).ravel().astype(np.float64),
            oracle_policy_id=log.policy[o].astype(np.int64).ravel(),
            type_belief=list(log.belief[i].reshape(n_s * n_t, -1).astype(np.float32)),
            scores=list(log.scores[i].reshape(n_s * n_t, -1).astype(np.float32)),
        )
        frames.append(pd.DataFrame(cols))
    df = pd.concat(frames, ignore_index=True)
    return df[list(EVALUATION_COLUMNS)]


# --------------------------------------------------------------------------- analysis


def recovery_curve(df: pd.DataFrame, method: str = "ei") -> pd.DataFrame:
    """Mean utility of ``method`` and of the oracle by tasks since the last human switch.

    Needs ``switch`` rows (a new human at each True). Returns one row per position:
    position, utility, oracle_utility, ratio_gap = (oracle - utility) / |oracle|, n.
    """
    d = df[df.method == method].sort_values(["seed", "task"]).copy()
    if d.empty:
        raise EvalError(f"recovery_curve: no rows for method {method!r}")
    d["segment"] = d.groupby("seed").switch.cumsum()
    d["position"] = d.groupby(["seed", "segment"]).cumcount()
    g = d.groupby("position").agg(utility=("utility", "mean"), oracle_utility=("oracle_utility", "mean"),
                                  n=("utility", "size")).reset_index()
    g["ratio_gap"] = (g.oracle_utility - g.utility) / g.oracle_utility.abs().clip(lower=1e-9)
    return g


def tasks_to_within(df: pd.DataFrame, method: str = "ei", tol: float = 0.1) -> int | None:
    """Tasks after a switch until ``method``'s mean utility is within ``tol`` of the oracle's (1 = the
    first task after the switch); None if never. Position p counts as reached when the mean utility
    at p is >= oracle - tol * |oracle|."""
    g = recovery_curve(df, method)
    ok = np.flatnonzero(g.utility.to_numpy() >= g.oracle_utility.to_numpy() - tol * g.oracle_utility.abs().to_numpy())
    return int(g.position.to_numpy()[ok[0]]) + 1 if ok.size else None


# --------------------------------------------------------------------------- short-term adaptation


def short_term(key, library: Library, types, type_names, n_tasks: int = 10, n_seeds: int = 4,
               sim_scenario: Scenario | None = None, proactive: str = "base",
               event_params: EventParams | None = None) -> pd.DataFrame:
    """Short-term adaptation: the proactive A-POMDP (library entry ``proactive``), the reactive
    baseline and no robot ("alone"), each against every type for ``n_tasks`` sequential tasks
    and ``n_seeds`` seeds. One row per (controller, type, seed, task), columns
    ``tables.SHORT_TERM_COLUMNS``. The rollouts are ``fidelity.short_term.short_term_rollouts``'s: the pair
    (type, seed) sees the same random numbers under each controller (paired units).
    """
    from fabric_jax.fidelity.short_term import short_term_rollouts

    check_library(library)
    types = _traits(types) if isinstance(types, HumanType) else types
    n_t = n_humans(types)
    type_names = tuple(type_names or ())
    if type_names and len(type_names) != n_t:
        raise EvalError(f"short_term: type_names has {len(type_names)} names for {n_t} types")
    if proactive not in library.names:
        raise EvalError(f"short_term: no library entry {proactive!r} for the proactive controller "
                        f"(entries: {list(library.names)})")
    if not isinstance(n_seeds, (int, np.integer)) or n_seeds < 1:
        raise EvalError(f"short_term: n_seeds must be a positive integer, got {n_seeds!r}")
    i = library.index(proactive)
    if int(np.asarray(library.kinds)[i]) != ctl.APOMDP:
        raise EvalError(f"short_term: entry {proactive!r} is not an A-POMDP")
    base = take(library.robot_policies, i)
    react = take(library.robot_policies, library.index("reactive")) if "reactive" in library.names else None
    if react is not None and int(np.asarray(react.kind)) != ctl.REACTIVE:
        react = None  # stack_controllers' default: the reactive controller on the base entry's model
    sc = dataclasses.replace(Scenario() if sim_scenario is None else sim_scenario, n_tasks=int(n_tasks),
                             obs_model=library.obs_model)
    # the fidelity stage's comparison (one implementation): common random numbers across the three controllers,
    # and the same compiled rollout as that stage's (one trace per process for both)
    df = short_term_rollouts(key, base, react, types, sc, n_seeds=int(n_seeds),
                             type_names=type_names if type_names else None, env_params=event_params)
    df = df.astype({"task_success": bool, "warnings": np.int64})
    return df[list(SHORT_TERM_COLUMNS)]
