"""The two study settings of FABRIC, and rollouts of a batch of ``EnvParams`` in one jitted call.

Settings (``experiment=simulation_study`` and the default run select them in the pipeline):

- **Simulation study** (``simulation_study``): the 11-state simulation A-POMDP and its library
  of 14 published policies (``base``, ``policy1..12``, ``reactive``) against the 10 published
  human types (POMDPX MDPs), both shipped with the package (``fabric_jax/models/data/sim_library``,
  ``fabric_jax/humans/data/sim_types``; GPL-3.0, see the README there). One package per task:
  the task succeeds when either partner inspects and stores it, fails when the human gives up
  (GlobalFail) or the belt runs it into the uninspected container after the belt wait.
  The types' traits come from their names (``humans.model.traits_from_name``).
- **User study** (``user_study_scenario``): the 12-state user-study A-POMDP, 10 cubes per task
  under the colour rules of the physical setup (success at 7, fail at 3); the known types are
  the 16 trait corners.

``run_study(key, robot_policies, humans, scenario, env_params, n_seeds)`` rolls every (policy,
type, seed) out under every setting of a batch of ``EnvParams`` (leading axis on every leaf,
``params.stack_env_params``): ``vmap`` over the settings inside one ``jit`` (the scenario is
static), in chunks of ``chunk`` settings so memory stays bounded. It returns a
``StudySummary`` of per-pair statistics (the 6-bit code histogram, task utilities and
outcomes), which is what the calibration compares with the original's models.
"""

from __future__ import annotations

import dataclasses
import functools
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import jitcache
from fabric_jax.sim import rollout as ro
from fabric_jax.sim.params import EnvParams, check_env_params
from fabric_jax.sim.tasks import TaskConfig, default_task_config

__all__ = ["SETTINGS", "HAND_SET", "setting_scenario", "setting_env_params", "SIM_POLICIES", "SIM_TYPES",
           "simulation_files", "simulation_task_config", "simulation_scenario", "simulation_human_config",
           "user_study_scenario", "simulation_study", "Study", "StudySummary", "run_study", "summarise",
           "n_settings", "RECORDED_FROM", "SIM_BELIEF_HUMANS",
           "SIM_STATE_HUMANS", "SIM_LOGGED_HUMANS", "logged_action_counts", "simulation_types", "SIM_SAMPLER_MIN_WITHOUT_TASKROBOT", "SENSING_RULE_FIELDS", "sensing_rules_of"]

#: The simulation study's library, in the order of the original's trained models (``policies``).
SIM_POLICIES: tuple[str, ...] = ("base",) + tuple(f"policy{i}" for i in range(1, 13)) + ("reactive",)
#: The simulation study's human types, in the order of the original's trained models (``humtypes``).
SIM_TYPES: tuple[str, ...] = (
    "distracted_collaborative", "distracted_noncollaborative",
    "expert_nontired_collaborative", "expert_nontired_noncollaborative",
    "expert_tired_collaborative", "expert_tired_noncollaborative",
    "beginner_nontired_collaborative", "beginner_nontired_noncollaborative",
    "beginner_tired_collaborative", "beginner_tired_noncollaborative",
)


def simulation_files() -> tuple[list[Path], list[Path]]:
    """(policy files, type files) of the simulation study, shipped with the package, in
    ``SIM_POLICIES`` / ``SIM_TYPES`` order."""
    lib = resources.files("fabric_jax.models").joinpath("data", "sim_library")
    typ = resources.files("fabric_jax.humans").joinpath("data", "sim_types")
    pol = [Path(str(lib.joinpath(f"{p}.pomdpx"))) for p in SIM_POLICIES]
    types = [Path(str(typ.joinpath(f"{t}.POMDPx"))) for t in SIM_TYPES]
    for f in pol + types:
        if not f.is_file():
            raise FileNotFoundError(f"simulation study: packaged file {f} is missing (reinstall fabric_jax)")
    return pol, types


def simulation_task_config(same_action_timeout: float = 3.0, decision_latency: float = 0.2) -> TaskConfig:
    """One package per task: a single subtask whose success or failure ends the task."""
    return TaskConfig(n_subtasks=1, global_success=1, global_fail=1, same_action_timeout=same_action_timeout,
                      decision_latency=decision_latency, task_max=1, colours=("package",), trays=("storage",),
                      colour_order=(0,), task_names=("package",), task_types=("inspect_and_store",),
                      rules=(((0,),),), give_up_fails=True)


#: The belief humans (the simulation study's humans on 2026-12-20 before the logged-action humans): humans acting on a belief
#: (``HumanConfig.belief_weight``,
#: ``humans.model.human_belief``): 0.3 off their known state on where their own model predicts them (the original's
#: DESPOT humans had no observation variable, and their particle filter gave the particles off the reported state
#: 0.4 of the weight; the fitted 0.3 stands for that filter), an 8-step lookahead from the random policy's value,
#: temperature 1.1, epsilon 0: the best on the fit half of the original's logged action sequences (-0.409 nats per
#: action, held-out -0.428, against -0.538 / -0.568 for the humans that know their state, ``SIM_STATE_HUMANS``, the
#: default until 2026-12-19; the filter's nominal 0.4: -0.438 / -0.452), in the world tables as the original's
#: sampler read them (``SIM_SAMPLER_MIN_WITHOUT_TASKROBOT``). With the shipped calibration (the 2026-12-19b fit for
#: these humans, re-measured in that world: ``python -m pipelines.calibrate calibrate.start=... calibrate.ship=start``)
#: bench_fidelity 50 x 2 gives held-out TV 0.151 (0.217 before), Spearman 0.827, reactive best 0, base - random
#: +0.185, type separation 0.336; EI's regret on tests/test_fidelity_regret.py's grid 0.341 < best fixed 0.415 <
#: random 1.696 (on 30 other seeds: EI - fixed -0.052, SE 0.037).
#: ``simulation_human_config(**SIM_BELIEF_HUMANS)``: the belief humans.
SIM_BELIEF_HUMANS = dict(temperature=1.1, epsilon=0.0, horizon=8, leaf="random", belief_weight=0.3, action_prior=None)
#: The humans that know their state (the default until 2026-12-19): an 8-step lookahead from the random policy's
#: value, softmax at temperature 2.0, no uniform noise, chosen by likelihood on the original's logged actions
#: (-0.538 nats per action on the fit half, -0.568 held out; solved Q's best -0.615 / -0.637).
SIM_STATE_HUMANS = dict(temperature=2.0, epsilon=0.0, horizon=8, leaf="random", belief_weight=0.0, action_prior=None)
#: Humans acting on the original's logged actions (``HumanConfig.action_prior``): ``SIM_STATE_HUMANS``' planned
#: policy as a Dirichlet prior of weight 2 under each type's actions per state, counted from the original's logs
#: on the fit half of the cells (``logged_action_counts``: the held-out cells never lend their actions).
SIM_LOGGED_HUMANS = dict(SIM_STATE_HUMANS, action_prior=2.0)

#: The simulation study's humans (since 2026-12-20, its third fit): ``SIM_LOGGED_HUMANS``. With the original's
#: reactive robot (``SIM_REACTIVE``), the original's recorder (``fidelity.calibration.first_step_rates``), common
#: random numbers across policies (``run_study``) and the shipped calibration fitted for all of them (2026-12-20,
#: ``python -m pipelines.calibrate calibrate.start=calibrated``) bench_fidelity 200 x 4 under keys 0, 1, 2 gives
#: held-out TV 0.087 / 0.091 / 0.091 (0.080-0.083 on the cells without the reference's defects; floor 0.055),
#: Spearman 0.826-0.832, reactive best 0, base - random +0.022 / +0.015 / +0.026, type separation 0.366-0.371; EI's
#: regret on tests/test_fidelity_regret.py's grid 0.159 below the best fixed policy's 0.213 and random's 0.669
#: (EI - fixed -0.054, SE 0.030, 30 seeds). Before the recorder and reactive robot: TV 0.099, base - random +0.008.
SIM_HUMAN_TEMPERATURE = SIM_LOGGED_HUMANS["temperature"]
SIM_HUMAN_EPSILON = SIM_LOGGED_HUMANS["epsilon"]
SIM_HUMAN_HORIZON = SIM_LOGGED_HUMANS["horizon"]
SIM_HUMAN_LEAF = SIM_LOGGED_HUMANS["leaf"]
SIM_HUMAN_BELIEF_WEIGHT = SIM_LOGGED_HUMANS["belief_weight"]
SIM_HUMAN_ACTION_PRIOR = SIM_LOGGED_HUMANS["action_prior"]

#: The world's tables of the simulation study's sampler (``humans.model.Rules.sampler_min_without_taskrobot``, as
#: ``humans.model.MC_SAMPLER_RULES``): True, the original's reading (its 0.01 transitions impossible; closer to its
#: logged transitions); False is the world before 2026-12-20 (with its calibration, default humans: TV 0.217).
SIM_SAMPLER_MIN_WITHOUT_TASKROBOT = True


#: The sensing rules of the original's simulated human and observation agent by their names in
#: ``benchmarks/bench_fidelity.py --decompose`` (``humans.model.Rules`` fields, ``SAMPLER_SENSING``).
SENSING_RULE_FIELDS = dict(R1="sense_unstored_grasp_fails", R2="sense_warn_keeps_bits", R3="sense_withdrawn_grasp_idle")


def simulation_human_config(temperature: float = SIM_HUMAN_TEMPERATURE, epsilon: float = SIM_HUMAN_EPSILON,
                            horizon: int = SIM_HUMAN_HORIZON, leaf: str = SIM_HUMAN_LEAF,
                            belief_weight: float = SIM_HUMAN_BELIEF_WEIGHT,
                            sampler_min_without_taskrobot: bool = SIM_SAMPLER_MIN_WITHOUT_TASKROBOT,
                            sensing_rules: tuple[str, ...] | None = None,
                            takeover_ends_on_human_success: bool = False,
                            action_prior: float | None = SIM_HUMAN_ACTION_PRIOR):
    """The simulation study's humans (``HumanConfig``): the original simulator's sampler
    (``humans.model.MC_SAMPLER_RULES``; ``sampler_min_without_taskrobot``: its world tables as the original read
    them, ``SIM_SAMPLER_MIN_WITHOUT_TASKROBOT``; ``sensing_rules``: which of R1, R2, R3 (``SENSING_RULE_FIELDS``)
    its sensing follows, default ``MC_SAMPLER_RULES``' own; ``takeover_ends_on_human_success``: that rule of
    ``humans.model.Rules``, off by default), its action noise and planning horizon
    (``HumanConfig.horizon``, ``leaf``), and no fatigue or annoyance across tasks (the original trained its models
    with ``useTransitionFunction`` off). ``action_prior``: humans acting on the original's logged actions
    (``HumanConfig.action_prior``, ``SIM_LOGGED_HUMANS``; ``simulation_study`` gives its types the counts)."""
    import dataclasses as dc

    from fabric_jax.humans.model import MC_SAMPLER_RULES, HumanConfig

    rules = dc.replace(MC_SAMPLER_RULES, sampler_min_without_taskrobot=bool(sampler_min_without_taskrobot),
                       takeover_ends_on_human_success=bool(takeover_ends_on_human_success))
    if sensing_rules is not None:
        bad = [r for r in sensing_rules if r not in SENSING_RULE_FIELDS]
        if bad:
            raise ValueError(f"simulation_human_config: field 'sensing_rules': unknown {bad} (expected a subset of "
                             f"{sorted(SENSING_RULE_FIELDS)})")
        rules = dc.replace(rules, **{f: r in sensing_rules for r, f in SENSING_RULE_FIELDS.items()})
    return HumanConfig(rules=rules, temperature=temperature, epsilon=epsilon, fatigue=False,
                       annoyance=False, horizon=horizon, leaf=leaf, belief_weight=belief_weight,
                       action_prior=None if action_prior is None else float(action_prior))


def logged_action_counts(type_names, policy_names=SIM_POLICIES):
    """(T, S, A) float32: each type's actions per state in the original's logs (``fidelity.human_actions``), summed
    over the policies of its *fit* cells (``fidelity.metrics.cell_split``) whose reference holds no defective task
    (``fidelity.reference.reference_defects``), in ``humans.spec`` state and action order: what humans of
    ``HumanConfig.action_prior`` act on, learnt without the held-out cells."""
    from fabric_jax.fidelity.human_actions import human_action_counts
    from fabric_jax.fidelity.metrics import cell_split
    from fabric_jax.fidelity.reference import reference_defects
    from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES

    L = human_action_counts()
    unknown = ([n for n in type_names if n not in L.type_names or n not in SIM_TYPES]
               + [n for n in policy_names if n not in L.policy_names or n not in SIM_POLICIES])
    if unknown:
        raise ValueError(f"logged_action_counts: no logged actions for {unknown} (logged: {list(L.policy_names)} x "
                         f"{list(L.type_names)})")
    pi = [list(L.policy_names).index(p) for p in policy_names]
    ti = [list(L.type_names).index(t) for t in type_names]
    si = [list(L.state_names).index(x) for x in HUMAN_STATES]
    ai = [list(L.action_names).index(x) for x in HUMAN_ACTIONS]
    c = np.asarray(L.counts, np.float64)[np.ix_(pi, ti, si, ai)]  # (P, T, S, A)
    # the fit half is the whole study's checkerboard (SIM_POLICIES x SIM_TYPES), whatever cells are asked for
    full = cell_split(len(SIM_POLICIES), len(SIM_TYPES))
    fit = full[np.ix_([SIM_POLICIES.index(p) for p in policy_names], [SIM_TYPES.index(t) for t in type_names])]
    use = fit & reference_defects().clean_mask(policy_names, type_names)
    return (c * use[:, :, None, None]).sum(0).astype(np.float32)


def sensing_rules_of(rules) -> tuple[str, ...]:
    """The names (R1, R2, R3) of the sensing rules a ``humans.model.Rules`` follows."""
    return tuple(r for r, f in SENSING_RULE_FIELDS.items() if getattr(rules, f))


def simulation_scenario(n_tasks: int = 10, max_steps: int = 24, backend: str = "event", log_steps: bool = True,
                        human_config=None, **kw) -> ro.Scenario:
    """The simulation study's ``Scenario``: one package per task, the 12-class observation
    alphabet; for MJX a scene with one storage tray. human_config: default ``simulation_human_config()``; a
    config with the default ``Rules()`` gets the original's sampler rules (``MC_SAMPLER_RULES``)."""
    import dataclasses as dc

    from fabric_jax.humans.model import MC_SAMPLER_RULES, Rules
    from fabric_jax.sim.scene import SceneConfig

    tc = simulation_task_config()
    scene = kw.pop("scene", None) or SceneConfig(tray_x=(0.0,))
    hc = simulation_human_config() if human_config is None else human_config
    if hc.rules == Rules():
        hc = dc.replace(hc, rules=MC_SAMPLER_RULES)
    return ro.Scenario(n_tasks=n_tasks, max_steps=max_steps, task_config=tc, obs_model="simulation", backend=backend,
                       human_config=hc, log_steps=log_steps, scene=scene, setting="simulation_study", **kw)


def user_study_scenario(n_tasks: int = 10, max_steps: int = 64, backend: str = "event", log_steps: bool = True,
                        human_config=None, **kw) -> ro.Scenario:
    """The user study's ``Scenario``: 10 cubes per task under the physical setup's colour rules."""
    from fabric_jax.humans.model import HumanConfig

    tc = kw.pop("task_config", None) or default_task_config()
    return ro.Scenario(n_tasks=n_tasks, max_steps=max_steps, task_config=tc, obs_model="user_study", backend=backend,
                       human_config=human_config or HumanConfig(), log_steps=log_steps, **kw)


#: The study settings (``sim.setting`` in the pipeline config).
SETTINGS = ("user_study", "simulation_study")

#: Hand-set departures from ``default_env_params`` per setting (the defaults until a calibration
#: is shipped; a shipped calibration, ``fabric_jax.fidelity.calibrated_env_params``, overrides the
#: fields it has). In both, graspPlanning gets an answer from the human (its role in the A-POMDP's
#: transition model: it reveals whether the human needs help): a beginner goes on itself half
#: the time and leaves the cube to the robot otherwise, an expert always goes on. The belt waits longer than the
#: scene's 10 s, which loses cubes while the A-POMDP gathers information (measured, 16 known
#: types x 3 controllers x 4 seeds x 6 tasks: with 10 s the proactive robot's mean task utility is
#: -3.7 against the reactive's -1.1; with 30 s +4.1 against -4.2, warnings 2.0 against 8.0; the
#: simulation study's Spearman correlation with the original's performance means was best near
#: 20 s among 10 / 20 / 30 s).
HAND_SET: dict[str, dict] = {
    "simulation_study": {"event": {"wait_time": 20.0}, "robot_effect_prob": [0.0, 1.0, 0.0, 1.0, 1.0],
                         "plan_answer": [0.5, 1.0]},
    "user_study": {"event": {"wait_time": 30.0}, "robot_effect_prob": [0.0, 1.0, 0.0, 1.0, 1.0],
                   "plan_answer": [0.5, 1.0]},
}


def setting_scenario(setting: str, **kw) -> ro.Scenario:
    """``simulation_scenario(**kw)`` or ``user_study_scenario(**kw)`` by name (``SETTINGS``)."""
    if setting == "simulation_study":
        return simulation_scenario(**kw)
    if setting == "user_study":
        return user_study_scenario(**kw)
    raise ValueError(f"study setting {setting!r}: unknown (expected one of {SETTINGS})")


@functools.lru_cache(maxsize=32)
def setting_env_params(setting: str, scenario: ro.Scenario | None = None, calibrated: bool = True) -> EnvParams:
    """The default world of a setting: ``default_env_params(scenario)`` with ``HAND_SET[setting]``,
    then the shipped calibration's fields when the package has one (and ``calibrated``): the fields
    shared by both settings, then the setting's own (``fidelity.calibrated_env_params``).
    Cached per (setting, scenario) within a process."""
    from fabric_jax.sim.params import default_env_params, env_params_from_dict

    if setting not in HAND_SET:
        raise ValueError(f"study setting {setting!r}: unknown (expected one of {SETTINGS})")
    base = env_params_from_dict(HAND_SET[setting], base=default_env_params(scenario), source=f"HAND_SET[{setting}]")
    if calibrated:
        from fabric_jax import fidelity

        if fidelity.has_calibration():
            return fidelity.calibrated_env_params(base, setting=setting)
    return base


@dataclasses.dataclass(frozen=True, eq=False)
class Study:
    """A study setting ready to roll out: the library's controllers, the humans and their names."""

    name: str
    robot_policies: Any  # stacked RobotPolicy (leading axis n_policies)
    policy_names: tuple[str, ...]
    humans: Any  # traits (n_types, 4) or a stacked TableType
    type_names: tuple[str, ...]
    scenario: ro.Scenario
    library: Any = None  # the fabric_jax.abps.library.Library, when built from one


def simulation_types(human_config=None):
    """(TableType with a leading axis of 10, names): the simulation study's published types (``SIM_TYPES``); for
    humans of ``HumanConfig.action_prior`` (default ``simulation_human_config()``'s) with the original's logged
    actions of the fit cells (``logged_action_counts``) to act on."""
    from fabric_jax.abps.library import types_from_files

    hc = simulation_human_config() if human_config is None else human_config
    humans, names = types_from_files(simulation_files()[1])
    if hc.action_prior is not None:
        humans = humans.replace(action_counts=jnp.asarray(logged_action_counts(names)))
    return humans, names


#: The simulation study's reactive robot: the original simulator's (its ObservationAgent's map from observations to
#: the reactive MDP's states, ``fabric_jax.sim.controllers.OBSERVATION_AGENT``, with its 15 s time-out); the
#: ``library_from_files`` arguments (conf/experiment/simulation_study.yaml's library.reactive_*).
SIM_REACTIVE = dict(reactive_rules="observation_agent", reactive_time_limit=15.0)


def simulation_study(n_tasks: int = 10, max_steps: int = 24, backend: str = "event", pbvi_config=None,
                     solve_fn=None, human_config=None, log_steps: bool = False, reactive=None) -> Study:
    """The simulation study: the 14 packaged policies (the 13 POMDPs solved in one batch) and the
    10 packaged types. reactive: the reactive entry's ``library_from_files`` arguments (default
    ``SIM_REACTIVE``)."""
    from fabric_jax.abps.library import library_from_files

    pol, _ = simulation_files()
    lib = library_from_files(pol, pbvi_config=pbvi_config, solve_fn=solve_fn,
                             **(SIM_REACTIVE if reactive is None else reactive))
    sc = simulation_scenario(n_tasks=n_tasks, max_steps=max_steps, backend=backend, log_steps=log_steps,
                             human_config=human_config)
    humans, names = simulation_types(sc.human_config)
    return Study(name="simulation_study", robot_policies=lib.robot_policies, policy_names=tuple(lib.names),
                 humans=humans, type_names=tuple(names), scenario=sc, library=lib)


class StudySummary(NamedTuple):
    """Per (setting, pair) statistics of ``run_study`` (numpy).

    code6_counts: (n_settings, n_pairs, 64) valid decision steps per 6-bit code (summed over the
    pair's tasks); robot_grasps: (n_settings, n_pairs) decision steps in which the robot chose
    grasp; n_steps: (n_settings, n_pairs) valid decision steps; utility, task_success, warnings,
    human_contribution, efficiency, success_rate: (n_settings, n_pairs, n_tasks) per task;
    code6_task_hist: (n_settings, n_pairs, 64) the sum over the pair's tasks of each task's normalised
    histogram of its *recorded* steps (every valid step but the first ``RECORDED_FROM``), and
    n_recorded_tasks: (n_settings, n_pairs) the tasks with a recorded step: the original's observation
    model is their ratio per cell (``fabric_jax.fidelity.metrics``: how the original recorded it);
    code6_task_hist0 / n_recorded_tasks0: the same with every valid step recorded, the first too (the
    original's recorder caught a task's first step now and then, ``fidelity.reference.reference_recorder``);
    policy_id, type_id, seed: (n_pairs,) the grid.
    """

    code6_counts: Any
    robot_grasps: Any
    n_steps: Any
    utility: Any
    task_success: Any
    warnings: Any
    human_contribution: Any
    efficiency: Any
    success_rate: Any
    code6_task_hist: Any
    n_recorded_tasks: Any
    code6_task_hist0: Any
    n_recorded_tasks0: Any
    policy_id: Any
    type_id: Any
    seed: Any


#: Decision steps at the start of each task that the original's observation model did not record (its
#: recorder saw the human's actions from the second on: the first, in TaskHuman, was taken as given).
RECORDED_FROM = 1


def summarise(steps: ro.StepLog, tasks: ro.TaskLog):
    """Reduce one rollout's logs (leading axis n_pairs) to the ``StudySummary`` fields (jax)."""
    valid = steps.valid
    code = jnp.where(valid, steps.code6, 64)
    counts = jax.vmap(lambda c: jnp.bincount(c.ravel(), length=65)[:64])(code)
    n_tasks = valid.shape[1]

    def recorded(rec):  # (sum over tasks of each task's normalised histogram, tasks with a recorded step)
        slot = jnp.arange(n_tasks)[:, None] * 65 + jnp.where(rec, steps.code6, 64)  # (n_pairs, n_tasks, max_steps)
        per_task = jax.vmap(lambda c: jnp.bincount(c.ravel(), length=n_tasks * 65))(slot)
        per_task = per_task.reshape(-1, n_tasks, 65)[..., :64].astype(jnp.float32)
        n_rec = per_task.sum(-1, keepdims=True)
        hist = jnp.where(n_rec > 0, per_task / jnp.maximum(n_rec, 1.0), 0.0).sum(-2)
        return hist, (n_rec[..., 0] > 0).sum(-1).astype(jnp.int32)

    task_hist, n_rec = recorded(valid & (jnp.arange(valid.shape[-1]) >= RECORDED_FROM))
    task_hist0, n_rec0 = recorded(valid)
    grasps = jnp.sum((steps.robot_action == 1) & valid, axis=(1, 2)) if steps.robot_action is not None else \
        jnp.zeros(valid.shape[0], jnp.int32)
    return dict(code6_counts=counts.astype(jnp.int32), robot_grasps=grasps.astype(jnp.int32),
                n_steps=valid.sum((1, 2)).astype(jnp.int32), utility=tasks.utility, task_success=tasks.task_success,
                warnings=tasks.warnings, human_contribution=tasks.human_contribution, efficiency=tasks.efficiency,
                success_rate=tasks.success_rate, code6_task_hist=task_hist, n_recorded_tasks=n_rec,
                code6_task_hist0=task_hist0, n_recorded_tasks0=n_rec0)


@jitcache.jit(static_argnames=("scenario",))  # traced programs cached on disk
def _study_chunk(keys, robot_policies, humans, policy_ids, type_ids, env_batch, scenario):
    def one(env):
        steps, tasks = ro.rollout_traced(keys, robot_policies, humans, policy_ids, type_ids, env, scenario)
        return summarise(steps, tasks)

    return jax.vmap(one)(env_batch)


def n_settings(env_params: EnvParams) -> int:
    """Number of settings in a batch (1 for an unbatched EnvParams)."""
    g = np.shape(env_params.gamma)
    return int(g[0]) if g else 1


def run_study(key, robot_policies, humans, scenario: ro.Scenario, env_params: EnvParams, n_seeds: int = 1,
              chunk: int = 64, policy_ids=None, type_ids=None, common_keys: bool = True) -> StudySummary:
    """Every (policy, type, seed) under every setting of ``env_params``; one compile per chunk size.

    env_params: a batch (leading axis n_settings on every leaf) or one setting. The same keys
    (common random numbers) are used under every setting, so settings differ only by their
    parameters; with ``common_keys`` (default) also under every policy: a (type, seed)'s tasks draw
    the same numbers whichever robot works with the human, so policies are compared paired (their
    differences, the rankings and base - random, carry less sampling noise; each cell's own
    statistics are unchanged in distribution). policy_ids / type_ids: a subset of the grid
    (default: the full grid x n_seeds).
    The backend is ``scenario.backend`` (event or mjx); steps need not be logged
    (``log_steps=False`` keeps only the codes).
    """
    if not isinstance(env_params, EnvParams):
        raise TypeError(f"run_study: env_params must be EnvParams, got {type(env_params).__name__}")
    batched = np.ndim(env_params.gamma) == 1
    if not batched:
        env_params = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], env_params)
    check_env_params(env_params, "run_study: env_params")
    n_pol = int(np.shape(robot_policies.kind)[0])
    if policy_ids is None:
        pid, tid, seed = ro.pair_grid(n_pol, ro.n_humans(humans), n_seeds)
    else:
        pid, tid = np.asarray(policy_ids, np.int32), np.asarray(type_ids, np.int32)
        seed = np.zeros_like(pid)
    ro.check_batch(robot_policies, humans, pid, tid)
    if common_keys:  # one key per (type, seed), shared by the policies
        n_sd = int(seed.max()) + 1
        keys = jax.random.split(key, ro.n_humans(humans) * n_sd)[tid * n_sd + seed]
    else:
        keys = jax.random.split(key, len(pid))
    hum = humans if isinstance(humans, ro.TableType) else jnp.asarray(humans, jnp.float32)
    n = n_settings(env_params)
    chunk = max(1, min(int(chunk), n))
    out = []
    for start in range(0, n, chunk):
        idx = np.arange(start, start + chunk)
        idx = np.minimum(idx, n - 1)  # pad the last chunk with its last setting (same compile)
        sub = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[idx], env_params)
        if scenario.backend == "mjx":
            from fabric_jax.sim import mjx_backend

            sub = dict(scene=mjx_backend.scene_params(scenario.scene, scenario.task_config), env=sub)
            res = _study_chunk_mjx(keys, robot_policies, hum, jnp.asarray(pid), jnp.asarray(tid), sub, scenario)
        else:
            res = _study_chunk(keys, robot_policies, hum, jnp.asarray(pid), jnp.asarray(tid), sub, scenario)
        keep = min(chunk, n - start)
        out.append({k: np.asarray(v)[:keep] for k, v in res.items()})
    cat = {k: np.concatenate([o[k] for o in out]) for k in out[0]}
    return StudySummary(**cat, policy_id=pid, type_id=tid, seed=seed)


@functools.partial(jax.jit, static_argnames=("scenario",))
def _study_chunk_mjx(keys, robot_policies, humans, policy_ids, type_ids, bparams, scenario):
    scene = bparams["scene"]

    def one(env):
        steps, tasks = ro.rollout_traced(keys, robot_policies, humans, policy_ids, type_ids,
                                        dict(scene=scene, env=env), scenario)
        return summarise(steps, tasks)

    return jax.vmap(one)(bparams["env"])
