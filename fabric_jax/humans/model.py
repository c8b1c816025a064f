"""Trait-parameterised human types, their solved MDPs, and the pure step function.

A human *type* is a trait vector (``HumanType``) or an explicit MDP loaded from a
reference POMDPX file (``TableType``). ``make_params`` turns either into
``HumanParams``: robot-conditioned transition tables, the solved Q values and the
noisy action distribution. ``human_step`` draws the human's action and next state
given the robot's action; it is pure and vmappable over types, humans and seeds.

Robot-action rules (the original simulator's, made explicit; each can be switched off
in ``Rules``). "Task states" are all states but GlobalSuccess, GlobalFail, Recovery and
TaskRobot.

1. ``robot_effects``: before the human acts, a robot *grasp* puts a human in a task state
   into RobotInterfered, a robot *point* puts it into Evaluating (``pre[r, s]``), and a robot
   *graspPlanning* (the robot visibly preparing to take over, which the A-POMDP uses to find
   out whether the human needs help) makes it answer: it goes on itself (Evaluating) with
   probability ``plan_answer[0] + (plan_answer[1] - plan_answer[0]) * expertise`` (effective
   expertise; 0.5 for a type without traits; default ``plan_answer`` (0, 1)), else it leaves the
   cube to the robot (TaskRobot). Applied in ``human_step``, not in ``pre``: off by default, so
   ``pre`` is what the likelihood assumes. Each effect happens with
   the probability ``effect_prob[r]`` passed to ``human_step`` (default ``DEFAULT_EFFECT_PROB``:
   grasp and point always, graspPlanning never, i.e. the effect off; the simulator's
   ``EnvParams.robot_effect_prob`` sets them).
2. ``warn_received``: a warnRobot while the robot idles or cancels lands in RobotIsWarned.
3. ``recovery_absorbing``: Recovery (reached by walkAway, mostly from Tired) is absorbing
   for every action: a human who walked away does not come back within the task.
   ``walkaway_recovery`` (off by default) is the strong reading: *every* walkAway from a
   task state lands in Recovery. It makes the walk-away-prone beginners end every sequence
   in one uninformative state (their types become hard to tell apart by likelihood).
4. ``success_needs_grasp``: GlobalSuccess is reachable only by a human graspAttempt, or
   from RobotInterfered/TaskRobot (the robot grasped); other mass on it is removed and the
   row renormalised.
5. ``restart_on_terminal``: a step that starts in GlobalSuccess/GlobalFail starts the next
   subtask from TaskHuman instead (so one stream of decisions spans a whole task).
6. ``drop_impossible``: the reference's 0.01 "practically impossible" entries are kept by
   default (the reference README: the rows are valid distributions as published); with
   this flag entries <= ``impossible_eps`` are set to 0 and the rows renormalised
   (before rules 1-5, and before solving).

The original simulator's sampler (``Rules(mc_sampler=True)``; ``MC_SAMPLER_RULES``; the simulation study's
humans): the rules of ``human_mc_sampler.py`` and ``HumanAgent.cpp`` of the original (cangorur/
human_robot_collaboration) instead of 1-5. The human picks its action in its own state, not knowing the robot's
action of the same step (the two act at once); a warnRobot in TaskHuman or Evaluating is carried out as an idle;
the world draws the next state from the file's table with each row's smallest entries (the 0.01 "practically
impossible" ones) set to 0 and their mass added to its largest entry, and redraws a GlobalFail (nobody gives up),
a RobotInterfered not reached from RobotInterfered, and a GlobalSuccess after anything but a grasp (the table's
rows renormalised without them). A grasp's outcome is drawn from the human's own state first: a success
stands whatever the robot does; else a walkAway, or a human in Recovery, stays in (goes to) Recovery; a robot
grasp puts the human in RobotInterfered and the next state is drawn from that row; a robot point puts it in
Evaluating; a warnRobot while the robot idles or cancels lands in RobotIsWarned. graspPlanning has no effect.
The human plans (``Q``, ``pi``) with the file's tables as they are.

Planning horizon (``HumanConfig.horizon``, ``leaf``): by default a human acts on the solved infinite-horizon Q
(the user study's humans); with ``horizon`` H > 0 on the Q of an H-step lookahead whose leaves hold ``leaf``'s
value (default the uniform-random policy's, an uninformed rollout), a bounded planner such as the original's
online-DESPOT humans (the simulation study's, ``sim.study.simulation_human_config``, chosen by likelihood on the
original's logged actions: ``benchmarks/bench_human_likelihood.py``).

Belief (``HumanConfig.belief_weight``, the original's sampler only): the original's humans planned with DESPOT
over their POMDPX type, which has no observation variable, so their particle filter never removed a particle
and gave the particles in the reported state 0.6 of the weight, the rest 0.4 (``despot_MDP_human``'s
``ParticleBelief::Update``). With ``belief_weight`` w > 0 the human acts on ``human_belief``: 1 - w on its true
state, w on where its own model predicts it is (``HumanState.belief``, moved by the type's T and the chosen
action each step, reset to TaskHuman at a task's start by ``start_task``), by the softmax of the belief's
expected Q (``belief_action_probs``). ``sim.study.SIM_BELIEF_HUMANS``: w = 0.3, the best by likelihood on the
original's logged sequences (the filter's nominal 0.4 scores lower), the simulation study's default humans since
2026-12-20 (see there). The filter (4,096 particles, split from the one initial TaskHuman particle) drops the
particles that reach GlobalSuccess/GlobalFail; leaving the terminal states out of the prediction here scores
lower on the logged sequences (-0.420 vs -0.409 nats per action on the fit half, w 0.3, temperature 1.1), so the
prediction keeps them.

Responsive dynamics (per type, across the tasks of a scenario; ``HumanConfig``): after
``k_t`` tasks the stamina trait is scaled by ``1 - min(1, k_t / fatigue_tasks)``; with
``n_r`` tasks in which the robot interfered (grasped), collaborativeness is scaled by
``1 - min(1, n_r / k_t)``. Both shift the blend, hence T, R and the solved Q: call
``make_params`` again (``next_task`` then ``make_params``) at each task boundary.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import struct
from fabric_jax.humans import spec
from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES, TRAITS, TRAIT_WORDS, A, R_A, S
from fabric_jax.humans.tables import TraitBasis, blend, trait_basis
from fabric_jax.models.pomdp import MDP

__all__ = [
    "Rules", "HumanConfig", "HumanType", "TableType", "HumanParams", "HumanState",
    "known_types", "sample_types", "load_reference_type", "effective_traits", "make_params",
    "make_params_batch", "observed_action_probs", "initial_state", "human_step", "next_task", "ground_truth",
    "action_probs", "robot_tables", "TASK_STATES", "traits_from_name", "DEFAULT_EFFECT_PROB",
    "TERMINAL_STATES", "drop_impossible_transitions", "MC_SAMPLER_RULES", "SAMPLER_SENSING", "sampler_tables",
    "lookahead_q", "random_policy_value", "LOOKAHEAD_LEAVES", "WARN_AS_IDLE_STATES", "executed_action_probs",
    "human_belief", "predict_belief", "belief_action_probs", "start_task",
]

_s = spec.state
_a = spec.action
_r = spec.robot_action
TASK_STATES = tuple(s for s in HUMAN_STATES if s not in ("GlobalSuccess", "GlobalFail", "Recovery", "TaskRobot"))
_TASK_MASK = np.array([s in TASK_STATES for s in HUMAN_STATES])
TERMINAL_STATES = (_s("GlobalSuccess"), _s("GlobalFail"))  # indices of the absorbing end states


@dataclasses.dataclass(frozen=True)
class Rules:
    """Which robot-action rules apply (static; see the module docstring).

    sampler_min_without_taskrobot (with ``mc_sampler``): the world's tables as the original's sampler built them,
    a row's smallest entry taken without TaskRobot, so the files' 0.01 entries are impossible (``sampler_tables``;
    closer to the original's logged transitions). On in ``MC_SAMPLER_RULES`` (the simulation study's humans);
    off, the smallest entry is taken over all 12 states (TaskRobot's 0), so the 0.01 entries stay possible: the
    world of the calibrations and figures before 2026-12-20.

    sense_* (with ``mc_sampler``; the simulation study's 6-bit code, ``sim.event.true_observables`` and
    ``sim.event.sensed_grasp_failed``): the original's simulated human and observation agent recorded (found in its exp4
    logs, ``benchmarks/bench_fidelity.py --decompose``): ``sense_unstored_grasp_fails`` (R1) a grasp reads
    "grasp failed" unless it stores the package (its HumanAgent reported every outcome but GlobalSuccess as a
    failed grasp); ``sense_warn_keeps_bits`` (R2) a warning right after a look around or a grasp keeps that
    action's looking-around / grasp bits (the threaded warning was observed before the earlier flags dropped);
    ``sense_withdrawn_grasp_idle`` (R3) a grasp in the step the package ends without the human storing it reads
    detected + idle (the simulated human withdrew its grasp once the task was over).

    takeover_ends_on_human_success (with ``mc_sampler``; the event backend): a human grasp that reaches GlobalSuccess
    in the human's MDP while the robot is taking the package over ends the package in that step, stored by the robot.
    The original's logs never start a step from GlobalSuccess, and a human grasp during a take-over there ends with
    the robot's success; without the rule the robot keeps carrying and the human goes on from GlobalSuccess.
    Off by default (the shipped calibration was fitted without it).
    """

    robot_effects: bool = True
    warn_received: bool = True
    recovery_absorbing: bool = True
    walkaway_recovery: bool = False
    success_needs_grasp: bool = True
    restart_on_terminal: bool = True
    drop_impossible: bool = False
    impossible_eps: float = 0.01
    mc_sampler: bool = False
    sampler_min_without_taskrobot: bool = False
    sense_unstored_grasp_fails: bool = False
    sense_warn_keeps_bits: bool = False
    sense_withdrawn_grasp_idle: bool = False
    takeover_ends_on_human_success: bool = False

    def __post_init__(self):
        if self.sampler_min_without_taskrobot and not self.mc_sampler:
            raise ValueError("Rules.sampler_min_without_taskrobot: True needs mc_sampler=True (it shapes the "
                             "original sampler's world tables only)")
        for f in SAMPLER_SENSING + ("takeover_ends_on_human_success",):
            if getattr(self, f) and not self.mc_sampler:
                what = ("a sensing rule of the original simulator's humans and observation agent"
                        if f in SAMPLER_SENSING else "a rule of the original simulator's world")
                raise ValueError(f"Rules.{f}: True needs mc_sampler=True ({what})")


#: The sensing rules of the original's simulated human and observation agent (``Rules.sense_*``: R1, R2, R3).
SAMPLER_SENSING = ("sense_unstored_grasp_fails", "sense_warn_keeps_bits", "sense_withdrawn_grasp_idle")


#: The original simulator's sampler (see the module docstring), the simulation study's humans; its world tables as
#: the original read them (``sampler_min_without_taskrobot``: the files' 0.01 transitions impossible; since
#: 2026-12-20, with a calibration re-measured for it) and the sensing rules R1-R3 of its simulated human and
#: observation agent (``sense_*``; since 2026-12-20, calibration re-fitted for them).
MC_SAMPLER_RULES = Rules(mc_sampler=True, sampler_min_without_taskrobot=True, sense_unstored_grasp_fails=True,
                         sense_warn_keeps_bits=True, sense_withdrawn_grasp_idle=True)


#: Leaf values of the bounded lookahead (``HumanConfig.leaf``, ``lookahead_q``).
LOOKAHEAD_LEAVES = ("random", "zero", "optimal")


@dataclasses.dataclass(frozen=True)
class HumanConfig:
    """How a type becomes a human (static, hashable).

    temperature: softmax temperature on Q, in reward units (0 = greedy);
    epsilon: probability of a uniformly random action on top;
    fatigue / annoyance: responsive dynamics on/off; fatigue_tasks: tasks to full tiredness;
    episodic: solve with GlobalSuccess/GlobalFail as terminal (no reward once there). Off by
    default: the files make them absorbing with a per-step reward (+5 forever in
    GlobalSuccess) and their rewards are tuned for that; episodic solving makes every type
    prefer the per-step rewards of idling (Evaluating +2, Recovery +4) to finishing;
    vi_tol, vi_max_iter: value-iteration settings;
    horizon: 0 (default) = the action values are the solved infinite-horizon Q; H > 0 = the Q of an H-step
    lookahead (``lookahead_q``: H backups from ``leaf``), a bounded planner like the original simulator's
    humans (online DESPOT search) rather than a converged one;
    leaf: the value at the lookahead's leaves: "random" (the discounted value of the uniform-random policy, the
    rollout value of an uninformed default policy), "zero", or "optimal" (V*; any H then gives the solved Q);
    belief_weight: 0 (default) = the human acts knowing its state; w in (0, 1) = it acts on a belief that puts
    1 - w on its true state and w on where its own model predicts it is (``human_belief``; the original
    simulator's humans, whose DESPOT belief kept 0.4 off the true state; ``sim.study.SIM_BELIEF_HUMANS`` fits
    0.3). Only with the original's sampler (``Rules(mc_sampler=True)``);
    action_prior: None (default) = the human acts on its planned policy; w > 0 = a ``TableType`` with
    ``action_counts`` acts on their posterior mean per state, the planned policy a Dirichlet prior of weight w
    (pi = (counts + w pi_planned) / (n + w): observed actions where there are many, the plan where there are
    none). Only for humans that know their state (``belief_weight`` 0).
    """

    rules: Rules = Rules()
    temperature: float = 1.0
    epsilon: float = 0.05
    fatigue: bool = True
    annoyance: bool = True
    fatigue_tasks: float = 40.0
    episodic: bool = False
    vi_tol: float = 1e-5
    vi_max_iter: int = 5000
    horizon: int = 0
    leaf: str = "random"
    belief_weight: float = 0.0
    action_prior: float | None = None

    def __post_init__(self):
        a = self.action_prior
        if a is not None and (isinstance(a, bool) or not isinstance(a, (int, float, np.floating))
                              or not np.isfinite(a) or float(a) <= 0):
            raise ValueError(f"HumanConfig.action_prior: {a!r} (expected None or a number > 0)")
        if a is not None and float(self.belief_weight) > 0:
            raise ValueError(f"HumanConfig.action_prior: {a!r} needs belief_weight 0 (a human acting on a belief "
                             f"has no per-state policy to blend; got belief_weight {self.belief_weight!r})")
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)) or self.horizon < 0:
            raise ValueError(f"HumanConfig.horizon: {self.horizon!r} (expected an int >= 0; 0 = infinite horizon)")
        if self.leaf not in LOOKAHEAD_LEAVES:
            raise ValueError(f"HumanConfig.leaf: {self.leaf!r} (expected one of {LOOKAHEAD_LEAVES})")
        w = self.belief_weight
        if isinstance(w, bool) or not isinstance(w, (int, float, np.floating)) or not 0.0 <= float(w) < 1.0:
            raise ValueError(f"HumanConfig.belief_weight: {w!r} (expected a number in [0, 1))")
        if float(w) > 0 and not self.rules.mc_sampler:
            raise ValueError(f"HumanConfig.belief_weight: {w!r} needs the original's sampler rules "
                             "(Rules(mc_sampler=True)); the other rules act on the known state only")


@struct.dataclass
class HumanType:
    """A type as a trait vector. traits: (..., 4) in [0, 1], ``spec.TRAITS`` order; names: static labels."""

    traits: Any  # (..., 4) float32
    names: tuple[str, ...] = struct.static_field(default=())  # metadata


@struct.dataclass
class TableType:
    """A type given by explicit tables (e.g. a reference POMDPX file).

    T: (..., A, S, S) human-action transitions; R: (..., A, S, S); gamma: (...,); b0: (..., S);
    traits: (..., 4) the type's traits in ``spec.TRAITS`` order (-1: unknown, an average human),
    e.g. from the file name (``traits_from_name``). The tables stay as given (no trait blending),
    but the traits drive the physical skills in the simulator (speed, placement accuracy,
    fatigue growing with the tasks handled, as for trait types);
    action_counts: (..., S, A) actions observed per state (e.g. the original's logs) or None; with
    ``HumanConfig.action_prior`` the human acts on them (``make_params``).
    """

    T: Any  # (..., A, S, S) float32
    R: Any  # (..., A, S, S) float32
    gamma: Any  # (...,) float32
    b0: Any  # (..., S) float32
    name: str = struct.static_field(default="")  # metadata
    traits: Any = None  # (..., 4) float32 or None
    action_counts: Any = None  # (..., S, A) float32 or None


# words of a type's name -> (trait index, value); unmentioned traits are average (0.5)
_NAME_WORDS = {
    "expert": (0, 1.0), "beginner": (0, 0.0), "novice": (0, 0.0),
    "nontired": (1, 1.0), "non_tired": (1, 1.0), "tired": (1, 0.0),
    "attentive": (2, 1.0), "distracted": (2, 0.0),
    "collaborative": (3, 1.0), "noncollaborative": (3, 0.0), "non_collaborative": (3, 0.0),
}


def traits_from_name(name: str):
    """(4,) float32 traits read from a type's name (e.g. ``expert_tired_noncollaborative``).

    Words (separated by ``_``, ``-``, ``/``, space): expert / beginner (expertise 1 / 0), nontired
    / tired (stamina 1 / 0), attentive / distracted (attention 1 / 0), collaborative /
    noncollaborative (1 / 0); a trait not named is average (0.5). A name without any trait word
    gives -1 everywhere (unknown: the simulator treats it as an average human without fatigue).
    """
    import re

    low = str(name).lower()
    low = low.replace("non_tired", "nontired").replace("non_collaborative", "noncollaborative")
    words = [w for w in re.split(r"[_\-/\s.]+", low) if w]
    t = np.full(len(TRAITS), 0.5, np.float32)
    found = False
    for w in words:
        if w in _NAME_WORDS:
            i, v = _NAME_WORDS[w]
            t[i] = v
            found = True
    return t if found else np.full(len(TRAITS), -1.0, np.float32)


@struct.dataclass
class HumanParams:
    """Everything ``human_step`` needs for one type (leading batch axes allowed).

    traits: (4,) nominal traits (-1 for a TableType); eff_traits: (4,) after history;
    T: (A, S, S) the type's MDP (blended tables); R: (A, S, S); gamma: ();
    T_r: (R_A, A, S, S) transitions after the robot rules, indexed by the state the human
    acts in; pre: (R_A, S) int32 state the human acts in after the robot's action;
    Q: (A, S) the action values the human acts on (solved, or a bounded lookahead: ``HumanConfig.horizon``);
    pi: (S, A) action distribution; vi_converged: ();
    temperature, epsilon: () noise; rules: static; belief_weight: static, ``HumanConfig.belief_weight``.
    """

    traits: Any  # (..., 4) float32
    eff_traits: Any  # (..., 4) float32
    T: Any  # (..., A, S, S) float32
    R: Any  # (..., A, S, S) float32
    gamma: Any  # (...,) float32
    T_r: Any  # (..., R_A, A, S, S) float32
    pre: Any  # (..., R_A, S) int32
    Q: Any  # (..., A, S) float32
    pi: Any  # (..., S, A) float32
    vi_converged: Any  # (...,) bool
    temperature: Any  # (...,) float32
    epsilon: Any  # (...,) float32
    rules: Rules = struct.static_field(default=Rules())  # metadata (hashable)
    belief_weight: float = struct.static_field(default=0.0)  # metadata


@struct.dataclass
class HumanState:
    """The human's state and history (int32 scalars, or arrays for a batch).

    s: human state index; k_t: tasks handled; n_r: tasks in which the robot interfered;
    interfered: the robot grasped in the current task; n_fail: failed grasps in the current
    subtask; t: decision steps in the current task; belief: (..., S) float32 where the human's own model
    predicts it is after its last action (``human_belief``), or None: not tracked (a human of
    ``HumanConfig.belief_weight`` 0); ``start_task`` sets it at a task's start.
    """

    s: Any  # (...,) int32
    k_t: Any  # (...,) int32
    n_r: Any  # (...,) int32
    interfered: Any  # (...,) int32
    n_fail: Any  # (...,) int32
    t: Any  # (...,) int32
    belief: Any = None  # (..., S) float32 or None


# --------------------------------------------------------------------------- types


def known_types() -> HumanType:
    """The 16 corners of the trait cube, index ``i`` = bits (expertise, stamina, attention, collab), MSB first.

    Names like ``"expert/stamina-high/attentive/collaborative"``; traits (16, 4) float32.
    """
    corners = list(itertools.product((0, 1), repeat=4))
    names = tuple("/".join(TRAIT_WORDS[t][b] for t, b in zip(TRAITS, c)) for c in corners)
    return HumanType(traits=jnp.asarray(np.array(corners, np.float32)), names=names)


def sample_types(key, n: int, distribution: str = "beta", a: float = 2.0, b: float = 2.0,
                 low: float = 0.0, high: float = 1.0) -> HumanType:
    """``n`` unknown humans from the interior of the trait cube: traits (n, 4).

    distribution: ``"beta"`` (Beta(a, b) per trait, rescaled to [low, high]) or ``"uniform"`` on [low, high].
    """
    if not 0.0 <= low < high <= 1.0:
        raise ValueError(f"sample_types: need 0 <= low < high <= 1, got low={low}, high={high}")
    if distribution == "beta":
        if a <= 0 or b <= 0:
            raise ValueError(f"sample_types: beta parameters must be > 0, got a={a}, b={b}")
        u = jax.random.beta(key, a, b, (n, len(TRAITS)))
    elif distribution == "uniform":
        u = jax.random.uniform(key, (n, len(TRAITS)))
    else:
        raise ValueError(f"sample_types: distribution {distribution!r} (expected 'beta' or 'uniform')")
    return HumanType(traits=low + (high - low) * u, names=tuple(f"sampled/{i}" for i in range(n)))


def load_reference_type(path, traits=None) -> TableType:
    """A human type straight from a POMDPX human MDP (fullyObs), via ``fabric_jax.models.io.load_model``.

    traits: (4,) given beside the file; default ``traits_from_name`` of the file's stem.
    """
    from fabric_jax.models.io import load_model

    m = load_model(path)
    if not isinstance(m, MDP):
        raise ValueError(f"{path}: a human type must be a fully observable MDP, got {type(m).__name__}")
    if tuple(m.states) != HUMAN_STATES:
        raise ValueError(f"{path}: states {list(m.states)} (expected {list(HUMAN_STATES)})")
    if tuple(m.actions) != HUMAN_ACTIONS:
        raise ValueError(f"{path}: actions {list(m.actions)} (expected {list(HUMAN_ACTIONS)})")
    name = m.name or str(path)
    from pathlib import Path as _P

    tr = traits_from_name(_P(str(path)).stem) if traits is None else np.asarray(traits, np.float32)
    if tr.shape != (len(TRAITS),) or not np.all(np.isfinite(tr)) or not (
            np.all(tr == -1) or np.all((tr >= 0) & (tr <= 1))):
        raise ValueError(f"{path}: traits {tr!r} (expected {len(TRAITS)} values in [0, 1], or all -1)")
    return TableType(T=jnp.asarray(m.T, jnp.float32), R=jnp.asarray(m.R, jnp.float32),
                     gamma=jnp.asarray(m.gamma, jnp.float32), b0=jnp.asarray(m.b0, jnp.float32), name=name,
                     traits=jnp.asarray(tr))


def initial_state(k_t=0, n_r=0) -> HumanState:
    """A human in TaskHuman with ``k_t`` tasks handled, ``n_r`` of them interfered with."""
    z = jnp.int32(0)
    return HumanState(s=jnp.int32(_s("TaskHuman")), k_t=jnp.int32(k_t), n_r=jnp.int32(n_r),
                      interfered=jnp.bool_(False), n_fail=z, t=z)


# --------------------------------------------------------------------------- params


def effective_traits(traits, k_t, n_r, config: HumanConfig = HumanConfig()):
    """Traits (4,) after fatigue (stamina) and annoyance (collaborativeness) from the history."""
    traits = jnp.asarray(traits, jnp.float32)
    k = jnp.asarray(k_t, jnp.float32)
    tired = jnp.minimum(1.0, k / config.fatigue_tasks) if config.fatigue else 0.0
    annoy = jnp.minimum(1.0, jnp.asarray(n_r, jnp.float32) / jnp.maximum(k, 1.0)) if config.annoyance else 0.0
    scale = jnp.stack([jnp.float32(1.0), 1.0 - tired, jnp.float32(1.0), 1.0 - annoy]).astype(jnp.float32)
    return traits * scale


def drop_impossible_transitions(T, eps):
    """T (..., S) with entries <= eps (+1e-7) set to 0 and each row renormalised (a row left empty stays as it was)."""
    small = T <= eps + 1e-7
    keep = jnp.where(small, 0.0, T)
    s = keep.sum(-1, keepdims=True)
    return jnp.where(s > 0, keep / jnp.where(s > 0, s, 1.0), T)


def robot_tables(T, rules: Rules = Rules()):
    """Apply the robot-action rules to the human-action tables T (A, S, S).

    Returns ``(T_r (R_A, A, S, S), pre (R_A, S) int32)``: the human in state s facing robot
    action r acts in ``pre[r, s]`` and then moves by ``T_r[r, a, pre[r, s]]``.
    """
    T = jnp.asarray(T)
    task = jnp.asarray(_TASK_MASK)
    pre = np.tile(np.arange(S, dtype=np.int32), (R_A, 1))
    if rules.robot_effects:
        pre[_r("grasp"), _TASK_MASK] = _s("RobotInterfered")
        pre[_r("point"), _TASK_MASK] = _s("Evaluating")
    Tr = jnp.broadcast_to(T, (R_A,) + T.shape)
    eye = jnp.eye(S, dtype=T.dtype)
    ra = jnp.arange(R_A)[:, None, None, None]
    aa = jnp.arange(A)[None, :, None, None]
    ss = jnp.arange(S)[None, None, :, None]
    rec = eye[_s("Recovery")]
    if rules.walkaway_recovery:
        Tr = jnp.where((aa == _a("walkAway")) & task[None, None, :, None], rec, Tr)
    if rules.recovery_absorbing or rules.walkaway_recovery:
        Tr = jnp.where(ss == _s("Recovery"), rec, Tr)
    if rules.warn_received:
        quiet = (ra == _r("idle")) | (ra == _r("cancel"))
        Tr = jnp.where(quiet & (aa == _a("warnRobot")) & task[None, None, :, None], eye[_s("RobotIsWarned")], Tr)
    if rules.success_needs_grasp:
        gs = _s("GlobalSuccess")
        allowed = ((aa == _a("graspAttempt")) | (ra == _r("grasp"))
                   | (ss == _s("RobotInterfered")) | (ss == _s("TaskRobot")) | (ss == gs))
        cut = Tr.at[..., gs].set(0.0)
        tot = cut.sum(-1, keepdims=True)
        cut = jnp.where(tot > 0, cut / jnp.where(tot > 0, tot, 1.0), Tr)
        Tr = jnp.where(allowed, Tr, cut)
    return Tr, jnp.asarray(pre)


def sampler_tables(T, without_taskrobot: bool = False):
    """The original sampler's world tables from a file's T (A, S, S) (``Rules(mc_sampler=True)``).

    Per row the entries equal to the row's smallest (when it is below the largest) are set to 0 and their sum
    added to the largest entry; then GlobalFail, RobotInterfered (except from RobotInterfered) and GlobalSuccess
    (except after graspAttempt) are removed and the row renormalised, as the original's redraws do. A row left
    without mass keeps the first step's result (the original would redraw forever).

    without_taskrobot (``Rules.sampler_min_without_taskrobot``): as the original's sampler (``human_mc_sampler.py``)
    reads a file's table, without its last state (TaskRobot, ``[:-1, :-1]``; its simulated humans are never in
    it), so the smallest entry is taken over the other 11 states: the files' 0.01 "practically impossible" entries
    go, and TaskRobot is never drawn. False: over all 12 states, where TaskRobot's 0 is the smallest and the
    0.01 entries stay possible (the world before 2026-12-20). The original's logs (exp4
    ``raw_data.csv``, 7,859 look-around / idle steps beside an idle robot, outside Recovery) never show a 0.01
    transition: -0.696 nats per transition with it, -0.756 without (e.g. an expert idling in TaskHuman:
    TaskHuman 0.14, Evaluating 0.86 and nothing else in 557 steps). ``MC_SAMPLER_RULES`` has it on.
    """
    T = jnp.asarray(T)
    tr = _s("TaskRobot")
    col = jnp.arange(T.shape[-1]) != tr if without_taskrobot else jnp.ones(T.shape[-1], bool)
    big = jnp.asarray(jnp.finfo(T.dtype).max, T.dtype)
    lo = jnp.where(col, T, big).min(-1, keepdims=True)
    hi = jnp.where(col, T, -big).max(-1, keepdims=True)
    small = (T <= lo + 1e-7) & (lo < hi - 1e-7) & col
    first_max = jax.nn.one_hot(jnp.argmax(jnp.where(col, T, -big), -1), T.shape[-1], dtype=T.dtype)
    moved = jnp.where(small, 0.0, T) + first_max * jnp.where(small, T, 0.0).sum(-1, keepdims=True)
    aa = jnp.arange(T.shape[0])[:, None, None]
    ss = jnp.arange(T.shape[1])[None, :, None]
    tt = jnp.arange(T.shape[2])[None, None, :]
    banned = ((tt == _s("GlobalFail")) | ((tt == _s("RobotInterfered")) & (ss != _s("RobotInterfered")))
              | ((tt == _s("GlobalSuccess")) & (aa != _a("graspAttempt"))) | ((tt == tr) & (ss != tr) & ~col[tr]))
    cut = jnp.where(banned, 0.0, moved)
    tot = cut.sum(-1, keepdims=True)
    return jnp.where(tot > 0, cut / jnp.where(tot > 0, tot, 1.0), moved)


def action_probs(Q, temperature, epsilon):
    """pi (S, A) from Q (A, S): (1 - epsilon) softmax(Q / temperature) + epsilon / A; temperature 0 = greedy."""
    Q = jnp.asarray(Q).T
    tau = jnp.asarray(temperature, Q.dtype)
    greedy = (Q >= Q.max(-1, keepdims=True)).astype(Q.dtype)
    greedy = greedy / greedy.sum(-1, keepdims=True)
    soft = jax.nn.softmax((Q - Q.max(-1, keepdims=True)) / jnp.where(tau > 0, tau, 1.0), axis=-1)
    p = jnp.where(tau > 0, soft, greedy)
    return (1 - epsilon) * p + epsilon / Q.shape[-1]


def _solve(T, R, gamma, config):
    from fabric_jax.solvers.value_iteration import value_iteration

    mdp = MDP(T=T, R=R, gamma=gamma, b0=jnp.zeros(T.shape[-1], T.dtype).at[0].set(1.0))
    return value_iteration(mdp, tol=config.vi_tol, max_iter=config.vi_max_iter, validate=False)


def random_policy_value(T, R, gamma):
    """V (S,) of the uniform-random policy: solves (I - gamma * mean_a T) V = mean_a sum_s' T R. T, R: (A, S, S)."""
    T = jnp.asarray(T)
    r = (T * jnp.asarray(R)).sum(-1).mean(0)
    return jnp.linalg.solve(jnp.eye(T.shape[-1], dtype=T.dtype) - gamma * T.mean(0), r)


def lookahead_q(T, R, gamma, horizon: int, leaf):
    """Q (A, S) of an H-step lookahead: Q_1 = r + gamma T leaf, Q_{k+1} = r + gamma T max_a Q_k, returns Q_H.

    T, R: (A, S, S); gamma: (); horizon: static int >= 1; leaf: (S,) the value at the leaves.
    """
    if int(horizon) < 1:
        raise ValueError(f"lookahead_q: horizon {horizon!r} (expected >= 1)")
    T = jnp.asarray(T)
    r = (T * jnp.asarray(R)).sum(-1)  # (A, S) expected immediate reward
    backup = lambda V: r + gamma * jnp.einsum("ast,t->as", T, V)  # noqa: E731
    V = jax.lax.fori_loop(0, int(horizon) - 1, lambda _, V: backup(V).max(0), jnp.asarray(leaf, T.dtype))
    return backup(V)


def _planning_q(T, R, gamma, config):
    """(Q (A, S), converged ()) the human's action values under ``config`` (solved, or a bounded lookahead)."""
    if config.episodic:  # one reward for the solve and the lookahead alike
        R = R.at[:, jnp.asarray(TERMINAL_STATES), :].set(0.0)
    if config.horizon == 0 or config.leaf == "optimal":
        sol = _solve(T, R, gamma, config)
        if config.horizon == 0:
            return sol.Q, sol.converged
        return lookahead_q(T, R, gamma, config.horizon, sol.V), sol.converged
    g = jnp.asarray(gamma, jnp.float32)
    leaf = random_policy_value(T, R, g) if config.leaf == "random" else jnp.zeros(T.shape[-1], T.dtype)
    return lookahead_q(T, R, g, config.horizon, leaf), jnp.bool_(True)


def observed_action_probs(pi, counts, prior: float):
    """(..., S, A) the posterior mean of a human's per-state action distribution: ``counts`` (..., S, A) observed
    actions under a Dirichlet prior of weight ``prior`` (> 0) times the planned ``pi`` (..., S, A)."""
    c = jnp.asarray(counts, jnp.float32)
    return (c + prior * pi) / (c.sum(-1, keepdims=True) + prior)


def _params(traits, eff, T, R, gamma, config, counts=None):
    if config.rules.drop_impossible:
        T = drop_impossible_transitions(T, config.rules.impossible_eps)
    Q, converged = _planning_q(T, R, gamma, config)
    if config.rules.mc_sampler:  # the world's tables; the robot's effects are applied in human_step
        T_r = jnp.broadcast_to(sampler_tables(T, config.rules.sampler_min_without_taskrobot), (R_A,) + T.shape)
        pre = jnp.tile(jnp.arange(S, dtype=jnp.int32), (R_A, 1))
    else:
        T_r, pre = robot_tables(T, config.rules)
    temp = jnp.float32(config.temperature)
    eps = jnp.float32(config.epsilon)
    pi = action_probs(Q, temp, eps)
    if counts is not None and config.action_prior is not None:
        pi = observed_action_probs(pi, counts, float(config.action_prior))
    return HumanParams(traits=traits, eff_traits=eff, T=T, R=R, gamma=jnp.asarray(gamma, jnp.float32), T_r=T_r,
                       pre=pre, Q=Q, pi=pi, vi_converged=converged,
                       temperature=temp, epsilon=eps, rules=config.rules,
                       belief_weight=float(config.belief_weight) if config.rules.mc_sampler else 0.0)


def make_params(human, history: HumanState | None = None, config: HumanConfig = HumanConfig(),
                basis: TraitBasis | None = None) -> HumanParams:
    """Params of ONE type (``HumanType`` with traits (4,), a (4,) array, or a ``TableType``).

    history: the human's counters (k_t, n_r) for the responsive blend (None: a fresh human).
    Pure jax: jit/vmap it (or use ``make_params_batch``). Q is solved by value iteration, or with
    ``config.horizon`` > 0 is an H-step lookahead (``lookahead_q``).
    """
    if isinstance(human, TableType):
        T = jnp.asarray(human.T, jnp.float32)
        if human.traits is None:
            tr = eff = jnp.full((len(TRAITS),), -1.0, jnp.float32)
        else:
            tr = jnp.asarray(human.traits, jnp.float32)
            k_t, n_r = (0, 0) if history is None else (history.k_t, history.n_r)
            eff = jnp.where(tr[0] >= 0, effective_traits(jnp.clip(tr, 0.0, 1.0), k_t, n_r, config), tr)
        return _params(tr, eff, T, jnp.asarray(human.R, jnp.float32), human.gamma, config, human.action_counts)
    traits = jnp.asarray(human.traits if isinstance(human, HumanType) else human, jnp.float32)
    if traits.shape != (len(TRAITS),):
        raise ValueError(f"make_params: traits of shape {traits.shape} (expected ({len(TRAITS)},); vmap for batches)")
    basis = trait_basis() if basis is None else basis
    k_t, n_r = (0, 0) if history is None else (history.k_t, history.n_r)
    eff = effective_traits(jnp.clip(traits, 0.0, 1.0), k_t, n_r, config)
    T, R_next = blend(basis, eff)
    R = jnp.broadcast_to(R_next[:, None, :], T.shape)
    return _params(traits, eff, T, R, basis.gamma, config)


def _check_traits(traits):
    t = np.asarray(traits)
    if t.ndim != 2 or t.shape[1] != len(TRAITS):
        raise ValueError(f"traits of shape {t.shape} (expected (n, {len(TRAITS)}))")
    bad = np.argwhere(~np.isfinite(t) | (t < 0) | (t > 1))
    if len(bad):
        i, j = bad[0]
        raise ValueError(f"trait {TRAITS[j]} of type {i} is {t[i, j]} (expected in [0, 1])")


def make_params_batch(humans, history: HumanState | None = None, config: HumanConfig = HumanConfig()) -> HumanParams:
    """Params of a batch of types in one jitted, vmapped call (one batched value iteration).

    humans: ``HumanType`` with traits (n, 4), an (n, 4) array, or a ``TableType`` with a leading axis.
    history: a ``HumanState`` with (n,) counters, or None.
    """
    if isinstance(humans, TableType):
        return _batch_tables(humans, config)
    traits = humans.traits if isinstance(humans, HumanType) else humans
    if not isinstance(traits, jax.core.Tracer):
        _check_traits(traits)
    traits = jnp.asarray(traits, jnp.float32)
    n = traits.shape[0]
    if history is None:
        k_t = n_r = jnp.zeros((n,), jnp.int32)
    else:
        k_t = jnp.broadcast_to(history.k_t, (n,))
        n_r = jnp.broadcast_to(history.n_r, (n,))
    return _batch_traits(traits, k_t, n_r, trait_basis(), config)


@functools.partial(jax.jit, static_argnames=("config",))
def _batch_traits(traits, k_t, n_r, basis, config):
    def one(x, k, r):
        h = HumanState(s=jnp.int32(0), k_t=k, n_r=r, interfered=jnp.bool_(False), n_fail=jnp.int32(0), t=jnp.int32(0))
        return make_params(x, h, config, basis)

    return jax.vmap(one)(traits, k_t, n_r)


@functools.partial(jax.jit, static_argnames=("config",))
def _batch_tables(types, config):
    return jax.vmap(lambda t: make_params(t, None, config))(types)


# --------------------------------------------------------------------------- dynamics


#: Probability that each robot action (``spec.ROBOT_ACTIONS`` order) has its rule-1 effect.
DEFAULT_EFFECT_PROB = (0.0, 1.0, 0.0, 1.0, 0.0)


def human_step(key, params: HumanParams, state: HumanState, robot_action, effect_prob=None, plan_answer=None):
    """One decision step: ``(state', human_action)``. Pure; vmap over keys/params/states/actions.

    The robot's action acts first (rule 1, with probability ``effect_prob[robot_action]``,
    (R_A,), default ``DEFAULT_EFFECT_PROB``), the human then picks an action from ``pi`` in the
    resulting state and moves by the robot-conditioned table. plan_answer: (2,) the chance a human
    of expertise 0 / 1 goes on itself after a graspPlanning (see rule 1).
    """
    k_a, k_s, k_e, k_c = jax.random.split(key, 4)
    r = jnp.asarray(robot_action, jnp.int32)
    s = jnp.asarray(state.s, jnp.int32)
    n_fail = state.n_fail
    if params.rules.restart_on_terminal:
        term = (s == TERMINAL_STATES[0]) | (s == TERMINAL_STATES[1])
        s = jnp.where(term, _s("TaskHuman"), s)
        n_fail = jnp.where(term, 0, n_fail)
    ep = jnp.asarray(DEFAULT_EFFECT_PROB if effect_prob is None else effect_prob, jnp.float32)
    fires = jax.random.uniform(k_e) < ep[r]
    if params.rules.mc_sampler:
        return _sampler_step((k_a, k_s, k_c), params, state, s, n_fail, r, fires)
    e = jnp.where(params.eff_traits[0] >= 0, params.eff_traits[0], 0.5)
    pa = jnp.asarray((0.0, 1.0) if plan_answer is None else plan_answer, jnp.float32)
    answer = jnp.where(jax.random.uniform(k_c) < pa[0] + (pa[1] - pa[0]) * e, _s("Evaluating"), _s("TaskRobot"))
    plan = jnp.where(jnp.asarray(_TASK_MASK)[s] & params.rules.robot_effects, answer, s)
    target = jnp.where(r == _r("graspPlanning"), plan, params.pre[r, s])
    s_eff = jnp.where(fires, target, s)
    a = jax.random.categorical(k_a, jnp.log(params.pi[s_eff])).astype(jnp.int32)
    s_next = jax.random.categorical(k_s, jnp.log(params.T_r[r, a, s_eff])).astype(jnp.int32)
    failed = (a == _a("graspAttempt")) & (s_next == _s("FailedToGrasp"))
    new = state.replace(s=s_next, interfered=state.interfered | (r == _r("grasp")),
                        n_fail=jnp.where(failed, n_fail + 1, n_fail).astype(jnp.int32), t=state.t + 1)
    return new, a


#: States in which the original simulator carried a chosen warnRobot out as an idle (``Rules(mc_sampler=True)``).
WARN_AS_IDLE_STATES = (_s("TaskHuman"), _s("Evaluating"))
_WARN_AS_IDLE_MASK = np.isin(np.arange(S), WARN_AS_IDLE_STATES)


def executed_action_probs(pi, rules: Rules = MC_SAMPLER_RULES):
    """(..., S, A) distribution of the action carried out from the chosen one's ``pi`` (..., S, A): under the
    original's sampler a warnRobot in ``WARN_AS_IDLE_STATES`` is an idle (its mass moves to idle); else pi."""
    pi = jnp.asarray(pi)
    if not rules.mc_sampler:
        return pi
    warn = pi[..., _a("warnRobot")] * jnp.asarray(_WARN_AS_IDLE_MASK, pi.dtype)
    return pi.at[..., _a("idle")].add(warn).at[..., _a("warnRobot")].add(-warn)


def human_belief(predicted, s, weight: float):
    """(S,) the belief a human of ``HumanConfig.belief_weight`` acts on: ``1 - weight`` on its true state ``s``
    and ``weight`` on the states its own model predicts (``predicted`` (S,), renormalised without ``s``); all on
    ``s`` when the prediction has no mass elsewhere.

    The original simulator's humans planned with DESPOT over their POMDPX type, which has no observation
    variable: its particle filter (``ParticleBelief::Update`` of the original's ``despot_MDP_human``) moves every
    particle by the type's own tables and no observation removes any, then gives the particles in the state the
    world reports 0.6 of the weight and the others 0.4 (``weight`` 0.4). The prediction here is the particles'
    distribution (``predict_belief``); the filter's per-particle split and resampling are not modelled.
    """
    s = jnp.asarray(s, jnp.int32)
    pred = jnp.asarray(predicted, jnp.float32)
    true = jax.nn.one_hot(s, pred.shape[-1], dtype=pred.dtype)
    off = pred * (1.0 - true)
    tot = off.sum(-1, keepdims=True)
    return jnp.where(tot > 1e-12, (1.0 - weight) * true + weight * off / jnp.where(tot > 1e-12, tot, 1.0), true)


def predict_belief(belief, T, a):
    """(S,) where a human's own model predicts it is after action ``a`` from ``belief`` (S,): belief @ T[a]."""
    return jnp.asarray(belief) @ jnp.asarray(T)[a]


def belief_action_probs(Q, belief, temperature, epsilon):
    """(A,) the action distribution of a human acting on ``belief`` (S,): ``action_probs`` of the belief's
    expected action values Q @ belief (Q (A, S))."""
    return action_probs((jnp.asarray(Q) @ jnp.asarray(belief))[:, None], temperature, epsilon)[0]


def start_task(state: HumanState, config: HumanConfig) -> HumanState:
    """The human at a task's start: in TaskHuman; a human of ``config.belief_weight`` > 0 (the original's
    sampler) also believes it is there (the original restarted its humans' planner per task)."""
    state = state.replace(s=jnp.full_like(jnp.asarray(state.s, jnp.int32), _s("TaskHuman")))
    if config.rules.mc_sampler and config.belief_weight > 0:
        b = jax.nn.one_hot(jnp.asarray(state.s), S, dtype=jnp.float32)
        state = state.replace(belief=b)
    return state


def _chosen_action(key, params: HumanParams, state: HumanState, s):
    """(action, belief acted on or None) of a sampler human in its state ``s``."""
    if params.belief_weight > 0:
        if state.belief is None:
            raise ValueError("human_step: a human of belief_weight > 0 needs HumanState.belief (humans.model."
                             "start_task sets it at a task's start)")
        b = human_belief(state.belief, s, params.belief_weight)
        p = belief_action_probs(params.Q, b, params.temperature, params.epsilon)
        return jax.random.categorical(key, jnp.log(p)).astype(jnp.int32), b
    return jax.random.categorical(key, jnp.log(params.pi[s])).astype(jnp.int32), None


def _sampler_step(keys, params: HumanParams, state: HumanState, s, n_fail, r, fires):
    """``human_step`` under the original simulator's sampler (``Rules(mc_sampler=True)``, module docstring)."""
    k_a, k_s, k_g = keys
    W = params.T_r[0]  # (A, S, S) the world's tables (sampler_tables)
    a, b = _chosen_action(k_a, params, state, s)
    belief = state.belief if b is None else predict_belief(b, params.T, a)  # the planner moved by the chosen one
    a = jnp.where((a == _a("warnRobot")) & jnp.asarray(_WARN_AS_IDLE_MASK)[s], _a("idle"), a)
    grasp = a == _a("graspAttempt")
    outcome = jax.random.categorical(k_g, jnp.log(W[_a("graspAttempt"), s])).astype(jnp.int32)
    after = jnp.where(grasp, outcome, s)  # the state the rest of the step starts from
    robot_grasp = fires & (r == _r("grasp"))
    src = jnp.where(robot_grasp, _s("RobotInterfered"), after)
    drawn = jax.random.categorical(k_s, jnp.log(W[a, src])).astype(jnp.int32)
    quiet = (r == _r("idle")) | (r == _r("cancel"))
    s_next = jnp.where(
        grasp & (outcome == _s("GlobalSuccess")), outcome,
        jnp.where((after == _s("Recovery")) | (a == _a("walkAway")), _s("Recovery"),
                  jnp.where(robot_grasp, drawn,
                            jnp.where(grasp, outcome,
                                      jnp.where(fires & (r == _r("point")), _s("Evaluating"),
                                                jnp.where((a == _a("warnRobot")) & quiet, _s("RobotIsWarned"),
                                                          drawn))))))
    failed = grasp & (s_next == _s("FailedToGrasp"))
    new = state.replace(s=s_next.astype(jnp.int32), interfered=state.interfered | (r == _r("grasp")),
                        n_fail=jnp.where(failed, n_fail + 1, n_fail).astype(jnp.int32), t=state.t + 1,
                        belief=belief)
    return new, a


def next_task(state: HumanState) -> HumanState:
    """Close the current task: k_t += 1, n_r += interfered; the human starts the next in TaskHuman."""
    return HumanState(s=jnp.full_like(state.s, _s("TaskHuman")), k_t=state.k_t + 1,
                      n_r=state.n_r + jnp.asarray(state.interfered, jnp.int32),
                      interfered=jnp.zeros_like(state.interfered), n_fail=jnp.zeros_like(state.n_fail),
                      t=jnp.zeros_like(state.t))


def ground_truth(state: HumanState, apomdp_states: tuple[str, ...] = spec.APOMDP_STATES, repeat_fail: int = 2):
    """Index in ``apomdp_states`` of the A-POMDP state the robot should believe (``spec.GROUND_TRUTH``).

    FailedToGrasp counts as MayNotBeCapable only after ``repeat_fail`` failed grasps in the
    subtask (else TaskHuman); Evaluating maps to HumanDoingOk where the model has it. A target
    state missing from ``apomdp_states`` falls back to TaskHuman (e.g. NotWantHelp models).
    """
    names = list(apomdp_states)
    if "TaskHuman" not in names:
        raise KeyError(f"ground_truth: the A-POMDP states {names} lack TaskHuman")

    def idx(target):
        return names.index(target) if target in names else names.index("TaskHuman")

    table = []
    for h in HUMAN_STATES:
        target = spec.GROUND_TRUTH[h]
        if h == "Evaluating" and "HumanDoingOk" in names:
            target = "HumanDoingOk"
        table.append(idx(target))
    table = jnp.asarray(table, jnp.int32)
    s = jnp.asarray(state.s, jnp.int32)
    g = table[s]
    once = jnp.int32(idx("TaskHuman"))
    return jnp.where((s == _s("FailedToGrasp")) & (state.n_fail < repeat_fail), once, g)
