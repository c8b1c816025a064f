"""ABPS policy libraries: generated from a base A-POMDP, or given as POMDPX files.

``generate_library`` (issue 6, item 1):

1. N candidates: ``perturb_batch`` of the base model's T and O (Dirichlet around each row);
2. the base and the N candidates are solved in ONE batched PBVI call;
3. every candidate, the base and the reactive baseline are rolled out against M random
   humans (``sample_types``) for ``eval_tasks`` tasks: the *performance profile* of an
   entry is its per-human mean utility, a vector of length M (``evaluate_entries``: the
   scenario's backend, or the event backend, optionally with its durations and outcome rates
   calibrated from an MJX run of the named entries, ``evaluation``; the tasks of a pair one
   after another or side by side, ``side_by_side``: the same utilities);
4. the worst ``prune_fraction`` of the candidates by mean utility are pruned (and any
   candidate with a NaN bound or a non-finite profile);
5. the survivors are clustered by their profile (Euclidean) into ``k - n_named``
   clusters (k-medoids, or average-linkage agglomerative with scipy); each cluster's
   medoid is kept (near-duplicates merged);
6. the base (``"base"``) and the reactive baseline (``"reactive"``) are always kept.

Everything is reproducible per key; ``Library.report`` says for every candidate its
mean utility, whether it was pruned, its cluster, whether it is the medoid and why it
was kept or dropped.

``library_from_files`` builds a library from POMDPX robot models as they are (a
fully observable MDP file, e.g. ``reactive.pomdpx``, becomes the REACTIVE entry);
``types_from_files`` loads POMDPX human MDPs as ``TableType`` types.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from fabric_jax.humans.model import TableType, load_reference_type, sample_types
from fabric_jax.models.pomdp import MDP, POMDP, stack
from fabric_jax.models.perturb import perturb_batch
from fabric_jax.sim import controllers as ctl
from fabric_jax.sim.rollout import Scenario, rollout
from fabric_jax.solvers.pbvi import PBVIConfig, solve_pomdp_batch
from fabric_jax.solvers.policy import Policy
from fabric_jax.struct import take
from fabric_jax.vocab import REACTIVE_ACTIONS

__all__ = ["Library", "LibraryError", "generate_library", "library_from_files", "types_from_files",
           "check_library", "kmedoids", "obs_model_of", "evaluate_entries", "mjx_calibrated_world", "EVALUATIONS"]

EVALUATIONS = ("sim", "event", "event_mjx")  # generate_library(evaluation=...)


class LibraryError(ValueError):
    """A library (or its inputs) is invalid; the message names the entry/file/field."""


@dataclasses.dataclass(frozen=True, eq=False)
class Library:
    """A policy library (host container).

    names: (K,) entry names; robot_policies: stacked ``RobotPolicy`` (leading axis K; reactive
    entries carry the base model/policy for shape); models: stacked POMDP (K,);
    policies: stacked ``Policy`` (K,) with lower/upper bounds at b0 (the reactive entry's are
    the base's); kinds: (K,) int (controllers.APOMDP / REACTIVE / NONE);
    obs_model: the A-POMDP observation alphabet ("user_study" | "simulation");
    report: DataFrame, one row per candidate considered.
    """

    names: tuple[str, ...]
    robot_policies: ctl.RobotPolicy
    models: POMDP
    policies: Policy
    kinds: np.ndarray
    obs_model: str
    report: pd.DataFrame

    @property
    def n_policies(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"library: no entry named {name!r} (entries: {list(self.names)})") from None


def obs_model_of(model: POMDP) -> str:
    """The observation alphabet of an A-POMDP by its class count: 14 -> user_study, 12 -> simulation."""
    z = int(np.shape(model.O)[-1])
    if z == 14:
        return "user_study"
    if z == 12:
        return "simulation"
    raise LibraryError(f"library: model {model.name!r} has {z} observation classes (expected 14 or 12)")


def check_library(library: Library) -> None:
    """Refuse a library whose names/entries disagree in count or whose A-POMDP bounds are NaN."""
    n = len(library.names)
    for field, arr in (("robot_policies.kind", library.robot_policies.kind), ("kinds", library.kinds),
                       ("policies.lower", library.policies.lower), ("policies.upper", library.policies.upper)):
        if np.shape(arr)[:1] != (n,):
            raise LibraryError(f"library: {field} has shape {np.shape(arr)}, expected a leading axis of {n} "
                               f"(one per name)")
    if len(set(library.names)) != n:
        raise LibraryError(f"library: duplicate entry names in {list(library.names)}")
    kinds = np.asarray(library.kinds)
    for field in ("lower", "upper"):
        v = np.asarray(getattr(library.policies, field), np.float64)
        bad = np.argwhere(np.isnan(v) & (kinds == ctl.APOMDP))
        if bad.size:
            i = int(bad[0][0])
            raise LibraryError(f"library: entry {i} ({library.names[i]!r}) has a NaN {field} bound "
                               f"({len(bad)} such entries)")


# --------------------------------------------------------------------------- clustering


def _key_seed(key) -> np.ndarray:
    """Host seed words from a typed (``jax.random.key``) or raw (``PRNGKey``) key."""
    if jax.dtypes.issubdtype(getattr(key, "dtype", np.uint32), jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return np.asarray(key).ravel().astype(np.uint32)


def kmedoids(key, X, k: int, n_iter: int = 50):
    """k-medoids (alternating, k-medoids++ seeding) of the rows of X (n, d), Euclidean.

    Returns (medoids (k,) row indices, sorted; labels (n,) cluster index into medoids).
    Deterministic given the key. k >= n returns every row as its own medoid.
    """
    X = np.asarray(X, np.float64)
    n = X.shape[0]
    if k < 1:
        raise ValueError(f"kmedoids: k must be >= 1, got {k}")
    D = np.sqrt(((X[:, None, :] - X[None, :, :]) ** 2).sum(-1))
    if k >= n:
        return np.arange(n), np.arange(n)
    rng = np.random.default_rng(_key_seed(key))
    med = [int(rng.integers(n))]
    for _ in range(1, k):
        d2 = D[:, med].min(1) ** 2
        if d2.sum() <= 0:
            rest = [i for i in range(n) if i not in med]
            med.append(int(rest[0]))
        else:
            med.append(int(rng.choice(n, p=d2 / d2.sum())))
    med = np.array(med)
    for _ in range(n_iter):
        labels = D[:, med].argmin(1)
        new = med.copy()
        for c in range(k):
            members = np.flatnonzero(labels == c)
            if members.size:
                new[c] = members[D[np.ix_(members, members)].sum(1).argmin()]
        if np.array_equal(np.sort(new), np.sort(med)):
            med = new
            break
        med = new
    med = np.sort(med)
    return med, D[:, med].argmin(1)


def _agglomerative(X, k: int):
    from scipy.cluster.hierarchy import fcluster, linkage

    X = np.asarray(X, np.float64)
    n = X.shape[0]
    if k >= n:
        return np.arange(n), np.arange(n)
    labels = fcluster(linkage(X, method="average"), t=k, criterion="maxclust") - 1
    D = np.sqrt(((X[:, None, :] - X[None, :, :]) ** 2).sum(-1))
    med = []
    for c in np.unique(labels):
        members = np.flatnonzero(labels == c)
        med.append(members[D[np.ix_(members, members)].sum(1).argmin()])
    order = np.argsort(med)
    med = np.asarray(med)[order]
    remap = {int(c): i for i, c in enumerate(np.unique(labels)[order])}
    return med, np.array([remap[int(c)] for c in labels])


# --------------------------------------------------------------------------- generation


def _entries(models: POMDP, policies: Policy, kinds, reactive_time_limit, reactive_rules=ctl.TRIGGERS):
    """The stacked ``RobotPolicy`` of stacked models/policies (leading axis len(kinds)), built batched: the
    same pytree as stacking ``make_robot_policy`` per entry, without one slice and stack per entry."""
    rules = jnp.int32(ctl.reactive_rules_id(reactive_rules))
    return jax.vmap(ctl.make_robot_policy, in_axes=(0, 0, 0, None, None))(
        jnp.asarray(kinds, jnp.int32), models, policies, jnp.float32(reactive_time_limit), rules)


def evaluate_entries(key, robot_policies: ctl.RobotPolicy, humans, scenario: Scenario, env_params=None,
                     side_by_side: bool = False) -> tuple[np.ndarray, dict]:
    """Utilities (n_entries, n_humans, n_tasks) of every (entry, human) pair over ``scenario.n_tasks`` tasks.

    The pairs are the full grid (entry-major, ``rollout``'s order and keys). side_by_side: the tasks of a
    pair run side by side (``mjx_backend.rollout_pairs_parallel``, any backend: a few rounds instead of
    ``n_tasks`` tasks one after another; the same logs); else one after another (``rollout``).
    env_params: the world (default: the scenario's setting's). Returns (utilities, info): info has
    ``method``, ``backend`` and, side by side, the rounds and tick counts of ``rollout_pairs_parallel``.
    """
    from fabric_jax.sim.rollout import n_humans, pair_grid

    n_pol = int(np.shape(robot_policies.kind)[0])
    n_hum = n_humans(humans)
    info: dict = dict(method="side_by_side" if side_by_side else "sequential", backend=scenario.backend,
                      pairs=n_pol * n_hum, tasks=n_pol * n_hum * int(scenario.n_tasks))
    if side_by_side:
        from fabric_jax.sim.mjx_backend import rollout_pairs_parallel

        pid, tid, _ = pair_grid(n_pol, n_hum)
        from fabric_jax.sim.mjx_backend import sequential_tick_counts

        steps, tasks, par = rollout_pairs_parallel(key, robot_policies, humans, pid, tid, scenario, env_params)
        info.update({k: par[k] for k in ("rounds", "tasks_run", "widths", "settled", "compile_s", "round_s",
                                         "useful_ticks", "executed_ticks_per_round", "dependent_ticks",
                                         "executed_physics_steps", "useful_physics_steps") if k in par})
        # the same logs' depth had the tasks run one after another (``rollout``): the comparison's baseline
        seq = sequential_tick_counts(steps, scenario.scene.control_dt, scenario.scene.n_substeps)
        info["sequential"] = {k: seq[k] for k in ("dependent_ticks", "executed_physics_steps")}
    else:
        _, tasks, _ = rollout(key, robot_policies, humans, scenario, env_params=env_params)
    u = np.asarray(tasks.utility, np.float64)
    return u.reshape(n_pol, n_hum, int(scenario.n_tasks)), info


def mjx_calibrated_world(key, robot_policies: ctl.RobotPolicy, humans, scenario: Scenario, env_params=None,
                         side_by_side: bool = False, one_round: bool = False):
    """The world ``env_params`` (default: the scenario's setting's) with the event backend's durations,
    belt wait and placement rates fitted (``event.calibrate``) to an MJX rollout of every (entry, human)
    pair over ``scenario.n_tasks`` tasks: one after another (``rollout``), side by side (``side_by_side``:
    the same logs), or side by side in one round (``one_round``: every task at once, a later task from the
    history ``rollout_pairs_parallel`` guesses, the robot having interfered in every earlier one; a sample of
    MJX steps for the fit at one task's depth, not ``rollout``'s exact chain where the guess was wrong).
    Returns (EnvParams, info): info has ``steps`` (decision steps fitted on), ``rounds``, ``dependent_ticks``,
    ``executed_physics_steps`` and ``useful_physics_steps`` of the MJX rollout."""
    from fabric_jax.sim.params import as_env_params, fit_event_world
    from fabric_jax.sim.rollout import pair_grid

    sc = dataclasses.replace(scenario, backend="mjx", log_steps=True, log_poses=False)
    world = as_env_params(sc, env_params)
    if side_by_side or one_round:
        from fabric_jax.sim.mjx_backend import rollout_pairs_parallel
        from fabric_jax.sim.rollout import n_humans

        pid, tid, _ = pair_grid(int(np.shape(robot_policies.kind)[0]), n_humans(humans))
        rounds = dict(max_rounds=1, check_fixed_point=False) if one_round else {}
        steps, tasks, par = rollout_pairs_parallel(key, robot_policies, humans, pid, tid, sc, world, **rounds)
        counts = {k: par[k] for k in ("rounds", "dependent_ticks", "executed_physics_steps", "useful_physics_steps")}
    else:
        from fabric_jax.sim.mjx_backend import sequential_tick_counts

        steps, tasks, _ = rollout(key, robot_policies, humans, sc, env_params=world)
        seq = sequential_tick_counts(steps, sc.scene.control_dt, sc.scene.n_substeps)
        counts = {k: seq[k] for k in ("rounds", "dependent_ticks", "executed_physics_steps", "useful_physics_steps")}
    world, n_steps = fit_event_world(world, steps, tasks)
    return world, dict(steps=n_steps, **counts)


def generate_library(key, base: POMDP, n_candidates: int = 200, concentration: float = 50.0,
                     n_eval_humans: int = 32, eval_tasks: int = 4, prune_fraction: float = 0.5, k: int = 20,
                     cluster: str = "kmedoids", pbvi_config: PBVIConfig | None = None,
                     scenario: Scenario | None = None, include_reactive: bool = True,
                     reactive_time_limit: float = 8.0,
                     solve_fn: Callable[[POMDP, Any], Policy] | None = None, env_params=None,
                     reactive_rules="triggers",
                     evaluation: str = "sim", side_by_side: bool = False, calibration_one_round: bool = False,
                     return_info: bool = False):
    """A K-entry library from ``n_candidates`` perturbations of ``base`` (see module docstring).

    k: final size, including the named entries ("base", and "reactive" if include_reactive);
    scenario: the evaluation rollouts' scenario (its n_tasks is replaced by eval_tasks, its
    obs_model by the base's alphabet); solve_fn(models, key) -> Policy: the batch solver
    (default ``solve_pomdp_batch`` with ``pbvi_config``); env_params: the evaluation's world
    (default: the scenario's setting's).
    evaluation: ``"sim"`` the scenario's backend; ``"event"`` the event backend in that world;
    ``"event_mjx"`` the event backend with its durations, belt wait and placement rates calibrated
    (``mjx_calibrated_world``) from an MJX rollout of the named entries (base, reactive) against the
    same humans and tasks (the candidates' 131k MJX tasks at paper size are what the event backend
    saves). side_by_side: the rollouts' tasks side by side (``evaluate_entries``; the same utilities);
    calibration_one_round: the ``event_mjx`` calibration's MJX tasks side by side in one round
    (``mjx_calibrated_world(one_round=True)``: one task's depth instead of eval_tasks').
    return_info: also return a dict of how the evaluation ran (backend, rounds, tick counts, calibration).
    Returns the ``Library`` (and the info dict with ``return_info``).
    """
    if evaluation not in EVALUATIONS:
        raise LibraryError(f"generate_library: evaluation must be one of {EVALUATIONS}, got {evaluation!r}")
    if not isinstance(base, POMDP) or np.ndim(base.T) != 3:
        raise LibraryError("generate_library: base must be one unbatched POMDP")
    n_named = 1 + int(include_reactive)
    if n_candidates < 1:
        raise LibraryError(f"generate_library: n_candidates must be >= 1, got {n_candidates}")
    if k <= n_named:
        raise LibraryError(f"generate_library: k={k} leaves no room beside the {n_named} named entries")
    if not 0.0 <= prune_fraction < 1.0:
        raise LibraryError(f"generate_library: prune_fraction must be in [0, 1), got {prune_fraction}")
    if cluster not in ("kmedoids", "agglomerative"):
        raise LibraryError(f"generate_library: cluster must be 'kmedoids' or 'agglomerative', got {cluster!r}")
    if n_eval_humans < 1 or eval_tasks < 1:
        raise LibraryError("generate_library: n_eval_humans and eval_tasks must be >= 1")
    if n_candidates < k - n_named:
        raise LibraryError(f"generate_library: n_candidates={n_candidates} cannot fill k={k} entries "
                           f"({k - n_named} besides the {n_named} named ones)")
    obs_alpha = obs_model_of(base)
    k_pert, k_solve, k_hum, k_roll, k_clu = jax.random.split(key, 5)
    base_j = jax.tree_util.tree_map(jnp.asarray, base)
    cands = perturb_batch(k_pert, base_j, n_candidates, concentration)
    allm = jax.tree_util.tree_map(lambda b, c: jnp.concatenate([b[None], c]), base_j, cands)
    if solve_fn is None:
        cfg = pbvi_config or PBVIConfig()
        solve_fn = lambda m, kk: solve_pomdp_batch(m, cfg, kk)  # noqa: E731
    t0 = time.perf_counter()
    pols = solve_fn(allm, k_solve)
    jax.block_until_ready(pols.lower)
    t_solve = time.perf_counter() - t0
    n_all = n_candidates + 1
    kinds = np.full(n_all + int(include_reactive), ctl.APOMDP, np.int32)
    models_e, pols_e = allm, pols
    if include_reactive:
        kinds[-1] = ctl.REACTIVE
        models_e = take(allm, np.r_[np.arange(n_all), 0], device=True)
        pols_e = take(pols, np.r_[np.arange(n_all), 0], device=True)
    rps = _entries(models_e, pols_e, kinds, reactive_time_limit, reactive_rules)

    sc = dataclasses.replace(Scenario() if scenario is None else scenario, n_tasks=int(eval_tasks),
                             obs_model=obs_alpha, log_steps=False)
    humans = sample_types(k_hum, int(n_eval_humans)).traits
    info: dict = dict(evaluation=evaluation, solve_s=t_solve)  # seconds: wall, compiles included
    world = env_params
    if evaluation == "event_mjx":
        named = [0] + ([len(kinds) - 1] if include_reactive else [])
        t0 = time.perf_counter()
        world, cal = mjx_calibrated_world(jax.random.fold_in(k_roll, 1), take(rps, named, device=True), humans,
                                          sc, env_params, side_by_side, calibration_one_round)
        info.update(calibration_steps=cal["steps"], calibration_entries=len(named),
                    calibration_s=time.perf_counter() - t0,
                    calibration_mjx={k: v for k, v in cal.items() if k != "steps"})
    if evaluation != "sim":
        sc = dataclasses.replace(sc, backend="event")
    t0 = time.perf_counter()
    util, ev_info = evaluate_entries(k_roll, rps, humans, sc, world, side_by_side)
    info.update(ev_info, evaluation_s=time.perf_counter() - t0)
    prof = util.mean(-1)
    mean_u = prof.mean(1)

    lower = np.asarray(pols_e.lower, np.float64)
    upper = np.asarray(pols_e.upper, np.float64)
    cand = np.arange(1, n_all)
    invalid = np.isnan(lower[cand]) | np.isnan(upper[cand]) | ~np.all(np.isfinite(prof[cand]), 1)
    valid_c = cand[~invalid]
    n_prune = int(np.floor(prune_fraction * n_candidates))
    order = valid_c[np.argsort(mean_u[valid_c], kind="stable")]  # worst first
    # invalid candidates count toward the pruned fraction; pruning never leaves fewer than k - n_named
    n_prune_valid = min(max(0, n_prune - int(invalid.sum())), max(0, valid_c.size - (k - n_named)))
    if valid_c.size < k - n_named:
        warnings.warn(f"generate_library: only {valid_c.size} valid candidates (NaN bound or non-finite utility "
                      f"for {int(invalid.sum())}); the library has {valid_c.size + n_named} < k={k} entries",
                      stacklevel=2)
    pruned = set(order[:n_prune_valid].tolist())
    survivors = np.array(sorted(set(valid_c.tolist()) - pruned), int)
    n_keep = k - n_named
    if survivors.size == 0:
        med_idx, labels = np.array([], int), np.array([], int)
    elif cluster == "kmedoids":
        med_idx, labels = kmedoids(k_clu, prof[survivors], n_keep)
    else:
        med_idx, labels = _agglomerative(prof[survivors], n_keep)
    medoids = set(survivors[med_idx].tolist())

    rows = []
    cl = {int(s): int(c) for s, c in zip(survivors, labels)}
    for i in range(len(kinds)):
        is_react = include_reactive and i == len(kinds) - 1
        name = "reactive" if is_react else ("base" if i == 0 else f"cand_{i - 1:04d}")
        src = "reactive" if is_react else ("base" if i == 0 else "perturbed")
        if i == 0 or is_react:
            reason, kept = "named entry (always kept)", True
        elif i in medoids:
            reason, kept = "medoid of its cluster", True
        elif i in cl:
            reason, kept = f"merged into cluster {cl[i]} (near-duplicate profile)", False
        elif i in pruned:
            reason, kept = f"pruned: mean utility in the worst {prune_fraction:.0%}", False
        else:
            reason, kept = "invalid: NaN bound or non-finite utility", False
        rows.append(dict(candidate=i, name=name, source=src, mean_utility=mean_u[i], lower=lower[i],
                         upper=upper[i], pruned=i in pruned, cluster=cl.get(i, -1), medoid=i in medoids,
                         kept=kept, reason=reason))
    report = pd.DataFrame(rows)
    keep = [0] + sorted(medoids) + ([len(kinds) - 1] if include_reactive else [])
    names = tuple(report.name[keep])
    lib = Library(names=names, robot_policies=take(rps, keep, device=True),
                  models=take(models_e, keep, device=True), policies=take(pols_e, keep, device=True),
                  kinds=kinds[keep], obs_model=obs_alpha, report=report)
    check_library(lib)
    return (lib, info) if return_info else lib


# --------------------------------------------------------------------------- from files


def library_from_files(paths: Sequence, pbvi_config: PBVIConfig | None = None, key=None,
                       reactive_time_limit: float = 8.0,
                       solve_fn: Callable[[POMDP, Any], Policy] | None = None,
                       reactive_rules="triggers") -> Library:
    """A library of POMDPX (or any ``load_model`` format) robot models, as they are.

    Every POMDP is solved (one batch; all must share shapes and names); an MDP file becomes a
    REACTIVE entry (the reactive controller; it carries the first POMDP's model for shape), with
    ``reactive_rules`` (``controllers.REACTIVE_RULES``: "triggers", or "observation_agent", the original
    simulator's) and ``reactive_time_limit`` (s). Entry names are the file stems, in the order given.
    """
    from fabric_jax.models.io import load_model

    paths = [Path(p) for p in paths]
    if not paths:
        raise LibraryError("library_from_files: no files given")
    try:  # before any solve
        reactive_rules = ctl.reactive_rules_id(reactive_rules)
    except ValueError as e:
        raise LibraryError(f"library_from_files: {e}") from None
    loaded = [load_model(p) for p in paths]
    pom = [(p, m) for p, m in zip(paths, loaded) if isinstance(m, POMDP)]
    if not pom:
        raise LibraryError(f"library_from_files: no POMDP among {[str(p) for p in paths]}")
    p0, m0 = pom[0]
    for p, m in pom[1:]:
        for f in ("T", "O", "R", "b0"):
            if np.shape(getattr(m, f)) != np.shape(getattr(m0, f)):
                raise LibraryError(f"{p}: field {f} has shape {np.shape(getattr(m, f))}, {p0} has "
                                   f"{np.shape(getattr(m0, f))} (a library needs one model shape)")
        if tuple(m.states) != tuple(m0.states) or tuple(m.actions) != tuple(m0.actions):
            raise LibraryError(f"{p}: states/actions differ from {p0}")
    models = stack([m.replace(name="library", observations=m0.observations) for _, m in pom])
    models = jax.tree_util.tree_map(jnp.asarray, models)
    if solve_fn is None:
        cfg = pbvi_config or PBVIConfig()
        solve_fn = lambda m, kk: solve_pomdp_batch(m, cfg, kk)  # noqa: E731
    pols = solve_fn(models, jax.random.PRNGKey(0) if key is None else key)
    idx, kinds, rows, j = [], [], [], 0
    for p, m in zip(paths, loaded):
        if isinstance(m, POMDP):
            idx.append(j)
            kinds.append(ctl.APOMDP)
            j += 1
        elif isinstance(m, MDP):
            if not set(m.actions) <= set(REACTIVE_ACTIONS):
                raise LibraryError(f"{p}: an MDP entry must be a reactive model (actions idle/grasp/cancel), "
                                   f"got {list(m.actions)}")
            idx.append(0)
            kinds.append(ctl.REACTIVE)
        else:  # pragma: no cover
            raise LibraryError(f"{p}: unsupported model type {type(m).__name__}")
    kinds = np.asarray(kinds, np.int32)
    models_e, pols_e = take(models, idx, device=True), take(pols, idx, device=True)
    rps = _entries(models_e, pols_e, kinds, reactive_time_limit, reactive_rules)
    names = tuple(p.stem for p in paths)
    for i, (p, kd) in enumerate(zip(paths, kinds)):
        rows.append(dict(candidate=i, name=names[i], source=str(p), mean_utility=np.nan,
                         lower=float(np.asarray(pols_e.lower)[i]), upper=float(np.asarray(pols_e.upper)[i]),
                         pruned=False, cluster=-1, medoid=False, kept=True,
                         reason="given (reactive MDP)" if kd == ctl.REACTIVE else "given"))
    lib = Library(names=names, robot_policies=rps, models=models_e, policies=pols_e, kinds=kinds,
                  obs_model=obs_model_of(m0), report=pd.DataFrame(rows))
    check_library(lib)
    return lib


def types_from_files(paths: Sequence) -> tuple[TableType, tuple[str, ...]]:
    """POMDPX human MDPs as a stacked ``TableType`` (leading axis n) and their names (file stems)."""
    paths = [Path(p) for p in paths]
    if not paths:
        raise LibraryError("types_from_files: no files given")
    ts = [load_reference_type(p) for p in paths]
    for p, t in zip(paths[1:], ts[1:]):
        if np.shape(t.T) != np.shape(ts[0].T):
            raise LibraryError(f"{p}: T has shape {np.shape(t.T)}, {paths[0]} has {np.shape(ts[0].T)}")
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[dataclasses.replace(t, name="") for t in ts])
    return stacked, tuple(p.stem for p in paths)
