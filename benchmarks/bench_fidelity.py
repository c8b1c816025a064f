"""Fidelity benchmark: issue 14's targets at full size, and the calibration's throughput.

Measures
- the simulation study (14 published policies x 10 published types, one package per task, ``--sim-tasks`` x
  ``--sim-seeds`` per cell) against the original's trained models: held-out TV distance of the 6-bit code
  histograms, Spearman of the 10 x 14 performance means with mu_model, reactive-best types, base vs random
  selection, type separation (``fabric_jax.fidelity.report.simulation_study_fidelity``);
- the user study (the user-study A-POMDP solved by PBVI as the proactive robot, the reactive baseline, the human
  alone; the 16 known types; ``--short-tasks`` x ``--short-seeds``, common random numbers) with paired tests and
  the user-study targets (``fabric_jax.fidelity.short_term``);
- ``--settings N``: the calibration's batched rollout of N EnvParams settings of the simulation study in one
  jitted, vmapped call per chunk (settings per second, compile apart).

The world: ``--env default`` (``default_env_params``), ``calibrated`` (the package's shipped calibration) or an
EnvParams JSON. Writes one JSON (``--out``, default ``benchmarks/results/fidelity_<device>_<date>.json``).
Example (CPU, small): ``python benchmarks/bench_fidelity.py --sim-tasks 10 --short-tasks 2 --short-seeds 2``.
``--decompose RAW_DIR``: only what the held-out TV is made of, from the original's per-step logs (``decompose``).
``--defects RAW_DIR``: only the reference run's defective tasks per cell from the same logs (``defects``; ``--write``
also writes them as the package's ``fabric_jax/fidelity/data/sim_exp4_defects.json``).
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import platform
import time
from pathlib import Path

import jax
import numpy as np


def _env(spec, scenario, setting):
    """default: the setting's world without a calibration; calibrated: with the shipped one; else a JSON file
    on top of the uncalibrated world (its shared fields, then its ``settings[setting]`` ones, as the shipped
    calibration is read)."""
    from fabric_jax.sim import study as st
    from fabric_jax.sim.params import load_env_params

    base = st.setting_env_params(setting, scenario, calibrated=False)
    if spec == "default":
        return base
    if spec == "calibrated":
        from fabric_jax import fidelity

        return fidelity.calibrated_env_params(base, setting=setting)
    from fabric_jax.sim.params import env_params_from_dict

    p = load_env_params(spec, base=base)
    own = json.loads(Path(spec).read_text()).get("settings", {}).get(setting)
    return env_params_from_dict(own, base=p, source=f"{spec}: settings.{setting}") if own else p


def parse_raw_steps(raw_dir: Path):
    """The original's per-step logs (exp4 ``raw_data.csv`` files in ``raw_dir``, as ``bench_human_likelihood``'s
    ``--raw-dir``): per task dict(p, t, steps=[(state, action, code6 or -1)], outcome human | robot | fail, file,
    task, seconds: from the MANAGER's START row to the first end report, by the rows' ``update_received_time``), the
    HUMAN rows (the repeat after a task's end dropped) beside the OBSERVATION row of the same step (the human's
    6 observables, ``ABPS_BITS`` order)."""
    import csv

    from fabric_jax.humans.spec import HUMAN_STATES
    from fabric_jax.sim.study import SIM_POLICIES, SIM_TYPES

    files = sorted(list(Path(raw_dir).glob("*.csv")) + list(Path(raw_dir).glob("*/raw_data.csv")))
    if not files:
        raise FileNotFoundError(f"{raw_dir}: no *.csv or */raw_data.csv")
    strip = lambda x: x.strip("\"'")  # noqa: E731
    tasks = []
    for f in files:
        with open(f, newline="") as fh:
            rows = list(csv.reader(fh))
        if not rows:
            continue
        col = {n: i for i, n in reversed(list(enumerate(rows[0])))}
        ts = rows[0].index("action_taken_time") + 1
        rs = rows[0].index("update_received_time") + 1  # its secs
        cur, last = None, None
        for r in rows[1:]:
            who, tid = strip(r[col["who_reports"]]), r[col["task_id"]]
            if who == "MANAGER":
                cur = dict(task=tid, p=SIM_POLICIES.index(strip(r[col["robot_model"]]).replace(".pomdpx", "")),
                           t=SIM_TYPES.index(strip(r[col["human_model"]]).replace(".POMDPx", "")), human={}, obs={},
                           outcome="fail", ended=False, file=f.name if f.name != "raw_data.csv" else f.parent.name,
                           start=int(r[rs]), end=None)
                tasks.append(cur)
                last = None
            elif cur is None or tid != cur["task"]:
                continue
            status = strip(r[col["task_status"]])
            if status in ("SUCCESS", "FAIL") and not cur["ended"]:  # the first end report, whoever sent it
                cur["ended"] = True  # (a robot's success is often reported by SENSORS rows only)
                cur["outcome"] = "fail" if status == "FAIL" else (
                    "human" if strip(r[col["who_succeeded"]]) == "human" else "robot")
                cur["end"] = int(r[rs])
            if who == "HUMAN" and (r[ts], r[ts + 1]) != last:
                last = (r[ts], r[ts + 1])
                cur["human"][int(r[col["step_count"]])] = (HUMAN_STATES.index(strip(r[col["belief_state"]])),
                                                          int(strip(r[col["taken_action"]])))
            elif who == "OBSERVATION":
                ob = r[col["human_observables"]].strip("[]").split(",")
                cur["obs"][int(r[col["step_count"]])] = sum((o.strip() == "True") << i for i, o in enumerate(ob))
    return [dict(p=k["p"], t=k["t"], outcome=k["outcome"], file=k["file"], task=int(k["task"]),
                 seconds=None if k["end"] is None else k["end"] - k["start"],
                 steps=[(*k["human"][j], k["obs"].get(j, -1)) for j in sorted(k["human"])]) for k in tasks]


def defects(raw_dir: Path) -> dict:
    """The reference run's defective tasks (``fidelity.reference.defective_tasks``: a package failing sooner than
    ``DEFECT_MAX_SECONDS`` after its start) per (policy, type) cell of the original's per-step logs, in the schema of
    ``fidelity.reference.load_reference_defects``. Tasks without an end report are logged but never defects."""
    from fabric_jax.fidelity.reference import DEFECT_MAX_SECONDS, DEFECTS_SCHEMA, defective_tasks
    from fabric_jax.sim.study import SIM_POLICIES, SIM_TYPES

    tasks = parse_raw_steps(raw_dir)
    ended = [k for k in tasks if k["seconds"] is not None]
    bad = defective_tasks([k["outcome"] for k in ended], [k["seconds"] for k in ended])
    P, T = len(SIM_POLICIES), len(SIM_TYPES)
    n, d = np.zeros((P, T), int), np.zeros((P, T), int)
    for k in tasks:
        n[k["p"], k["t"]] += 1
    listed = []
    for k, b in zip(ended, bad):
        if b:
            d[k["p"], k["t"]] += 1
            listed.append([k["file"], k["task"], SIM_POLICIES[k["p"]], SIM_TYPES[k["t"]], k["seconds"]])
    fails = sorted(k["seconds"] for k, b in zip(ended, bad) if k["outcome"] == "fail" and not b)
    return dict(schema=DEFECTS_SCHEMA, source="cangorur/human_robot_collaboration (GPL-3.0), code/results/"
                "exp4_training/exp4_parts/*/raw_data.csv: MANAGER START rows and the first SUCCESS / FAIL report "
                "of each task (update_received_time secs)",
                rule=f"a package failing sooner than {DEFECT_MAX_SECONDS:g} s after its start; the shortest other "
                     f"failure lasts {fails[0] if fails else float('nan')} s",
                policy_names=list(SIM_POLICIES), type_names=list(SIM_TYPES), defective=d.tolist(),
                logged=n.tolist(), tasks=listed)


def recorder(raw_dir: Path) -> dict:
    """Per (policy, type) cell of the original's per-step logs: its tasks with a decision step (defective ones,
    ``fidelity.reference.defective_tasks``, left out) and those whose first decision step has an OBSERVATION row,
    in the schema of ``fidelity.reference.load_reference_recorder``."""
    from fabric_jax.fidelity.reference import RECORDER_SCHEMA, defective_tasks
    from fabric_jax.sim.study import SIM_POLICIES, SIM_TYPES

    tasks = [k for k in parse_raw_steps(raw_dir) if k["steps"]]
    bad = defective_tasks([k["outcome"] for k in tasks], [k["seconds"] if k["seconds"] is not None else 1e9
                                                          for k in tasks])
    P, T = len(SIM_POLICIES), len(SIM_TYPES)
    n, f = np.zeros((P, T), int), np.zeros((P, T), int)
    for k, b in zip(tasks, bad):
        if not b:
            n[k["p"], k["t"]] += 1
            f[k["p"], k["t"]] += k["steps"][0][2] != -1
    return dict(schema=RECORDER_SCHEMA, source="cangorur/human_robot_collaboration (GPL-3.0), code/results/"
                "exp4_training/exp4_parts/*/raw_data.csv: HUMAN rows (the decision steps) and the OBSERVATION row "
                "of the same step_count",
                rule="a task's first decision step is recorded when an OBSERVATION row carries its step_count; "
                     "defective tasks (fidelity.reference.defective_tasks) are left out",
                policy_names=list(SIM_POLICIES), type_names=list(SIM_TYPES), tasks=n.tolist(),
                first_recorded=f.tolist())


#: Sensing rules of the original's simulated human and observation agent (``--decompose``; ``humans.model.Rules``
#: ``sense_*``, ``sim.study.SENSING_RULE_FIELDS``): R1 a grasp reads "grasp failed" unless it stores the package
#: (HumanAgent.cpp calls attempt_grasp for every outcome but GlobalSuccess); R2 a warning right after a look
#: around / a grasp keeps that action's looking / grasp bits (the threaded warning is observed before the earlier
#: flags drop); R3 a grasp in the step the package ends without the human storing it reads detected + idle (the
#: simulated human withdraws a grasp once the task is over).
SENSING_RULES = ("R1", "R2", "R3")


@functools.lru_cache(maxsize=None)
def _sensed_code(a: int, nxt: int, away: bool, prev_a: int, prev_failed: bool, ends_unstored: bool, rules: tuple):
    """(6-bit code, away after, grasp failed) of one step under our simulation-study sensing with the original's
    sampler and the sensing rules ``rules`` (``sim.event.true_observables``, ``sensed_grasp_failed``; cached: few
    distinct inputs)."""
    import jax.numpy as jnp

    from fabric_jax.humans.model import Rules
    from fabric_jax.models.observations import abps_code6_sensed
    from fabric_jax.sim.event import sensed_grasp_failed, true_observables
    from fabric_jax.sim.study import SENSING_RULE_FIELDS

    rl = Rules(mc_sampler=True, **{SENSING_RULE_FIELDS[r]: True for r in rules})
    a, nxt, prev_a = jnp.int32(a), jnp.int32(nxt), jnp.int32(prev_a)
    true5, away = true_observables(a, nxt, jnp.bool_(away), True, rl, prev_a, jnp.bool_(ends_unstored))
    failed = sensed_grasp_failed(a, nxt, rl, prev_a, jnp.bool_(prev_failed))
    return int(abps_code6_sensed(jnp.concatenate([true5, jnp.zeros(4, bool)]), failed)), bool(away), bool(failed)


def replay_codes(steps, stored_by_human: bool, rules=()):
    """6-bit codes our simulation-study sensing (``sim.event.true_observables`` and ``sensed_grasp_failed`` with
    the original's sampler; the state after a task's last step GlobalSuccess where the human stored the package)
    gives a logged task's (state, action) steps; ``rules``: the subset of ``SENSING_RULES`` it follows."""
    from fabric_jax.humans.spec import state

    ok = state("GlobalSuccess")
    away, failed, prev, codes = False, False, -1, []
    for j, (s, a, _) in enumerate(steps):
        end = j + 1 == len(steps)
        nxt = steps[j + 1][0] if not end else (ok if stored_by_human else -1)
        c, away, failed = _sensed_code(int(a), int(nxt), bool(away), prev, failed, end and not stored_by_human,
                                       tuple(rules))
        prev = int(a)
        codes.append(c)
    return codes


def decompose(raw_dir: Path) -> dict:
    """What the held-out TV is made of, from the original's own logs: its logged observations against its ``.mat``
    (how far the logs reproduce the reference), its logged (state, action) steps through our sensing (the floor our
    sensing puts under any human model) and with each of ``SENSING_RULES`` added; the TV sampling alone puts
    between a reference of 50 tasks per cell and its own distribution (``fidelity.metrics.sampling_floor`` over the
    logged tasks of the held-out cells); the package outcomes and actions per package per type."""
    from fabric_jax.fidelity.metrics import cell_split, sampling_floor
    from fabric_jax.fidelity.reference import reference_models

    ref = reference_models().histograms
    P, T = ref.shape[:2]
    held = ~np.asarray(cell_split(P, T))
    tasks = parse_raw_steps(raw_dir)

    def tv(codes_of):
        H, n = np.zeros((P, T, 64)), np.zeros((P, T))
        for k in tasks:
            rec = [c for c in codes_of(k)[1:] if c >= 0]
            if rec:
                H[k["p"], k["t"]] += np.bincount(rec, minlength=64) / len(rec)
                n[k["p"], k["t"]] += 1
        d = 0.5 * np.abs(H / np.maximum(n[..., None], 1) - ref).sum(-1)
        return dict(heldout=float(d[held & (n > 0)].mean()), all=float(d[n > 0].mean()), cells=int((n > 0).sum()))

    out = dict(n_tasks=len(tasks), logged_observations=tv(lambda k: [c for *_, c in k["steps"]]))
    units = [(k["p"] * T + k["t"], [c for *_, c in k["steps"][1:] if c >= 0]) for k in tasks]
    units = [(c, np.bincount(r, minlength=64) / len(r)) for c, r in units if r]
    out["sampling_floor"] = sampling_floor(np.array([h for _, h in units]), np.ones(len(units)),
                                           np.array([c for c, _ in units]), mask=held.ravel())
    for i in range(len(SENSING_RULES) + 1):
        rules = SENSING_RULES[:i]
        out["our_sensing" + "".join(f"+{r}" for r in rules)] = tv(
            lambda k: replay_codes(k["steps"], k["outcome"] == "human", rules))
    from fabric_jax.sim.study import SIM_TYPES

    out["per_type"] = {SIM_TYPES[t]: dict(
        actions_per_package=float(np.mean([len(k["steps"]) for k in tasks if k["t"] == t])),
        **{o: float(np.mean([k["outcome"] == o for k in tasks if k["t"] == t])) for o in ("human", "robot", "fail")})
        for t in range(T)}
    return out


def _clean(o):
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    return o


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sim-tasks", type=int, default=100, help="packages per (policy, type, seed)")
    ap.add_argument("--sim-seeds", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=24, help="decision steps per package")
    ap.add_argument("--short-tasks", type=int, default=6, help="user study: tasks per (controller, type, seed)")
    ap.add_argument("--short-seeds", type=int, default=8)
    ap.add_argument("--short-max-steps", type=int, default=64,
                    help="user study: decision steps per task (a task cut there counts as failed)")
    ap.add_argument("--env", default="calibrated", help="default | calibrated | an EnvParams JSON")
    ap.add_argument("--settings", type=int, default=0, help="also time a batch of N settings (calibration)")
    ap.add_argument("--settings-tasks", type=int, default=20)
    ap.add_argument("--chunk", type=int, default=64)
    ap.add_argument("--n-beliefs", type=int, default=64)
    ap.add_argument("--n-alphas", type=int, default=128)
    ap.add_argument("--max-iter", type=int, default=200)
    ap.add_argument("--upper", default="fib", choices=("fib", "sawtooth"),
                    help="the solver's upper bound (default fib, the pipeline's conf/solver; before 2026-12-20 d sawtooth)")
    ap.add_argument("--backend", default="event")
    ap.add_argument("--no-user", action="store_true")
    ap.add_argument("--no-sim", action="store_true", help="skip the simulation study (user study only)")
    ap.add_argument("--give-up-fails", action="store_true",
                    help="user study: a human giving up fails the subtask at once (the rule before 2026-12-18)")
    ap.add_argument("--human-horizon", type=int, default=None,
                    help="simulation study humans: lookahead steps (0 = solved Q; default the study's)")
    ap.add_argument("--human-temperature", type=float, default=None)
    ap.add_argument("--human-epsilon", type=float, default=None)
    ap.add_argument("--human-leaf", default=None, help="random | zero | optimal")
    ap.add_argument("--human-belief-weight", type=float, default=None,
                    help="simulation study humans: weight off the known state (HumanConfig.belief_weight)")
    ap.add_argument("--sampler-min-without-taskrobot", choices=("true", "false"), default=None,
                    help="simulation study: the world's tables as the original's sampler read them (true) or the "
                         "world before 2026-12-20 (false) (humans.model.Rules.sampler_min_without_taskrobot; "
                         "default the study's)")
    ap.add_argument("--sensing-rules", default=None,
                    help="simulation study: the original's sensing rules to follow, comma-separated R1,R2,R3, or "
                         "none (humans.model.Rules.sense_*; default the study's)")
    ap.add_argument("--takeover-ends", choices=("true", "false"), default=None,
                    help="simulation study: a human grasp reaching GlobalSuccess during a robot take-over ends the "
                         "package, the robot storing it (humans.model.Rules.takeover_ends_on_human_success; default "
                         "the study's: off)")
    ap.add_argument("--logged-actions", default=None, metavar="W",
                    help="simulation study: humans acting on the original's logged actions of the fit cells, the "
                         "planned policy of the humans that know their state a prior of weight W (HumanConfig."
                         "action_prior, sim.study.SIM_LOGGED_HUMANS, the study's default W 2), or none: the humans "
                         "act on their plan (with --human-belief-weight: the belief humans)")
    ap.add_argument("--decompose", type=Path, default=None, metavar="RAW_DIR",
                    help="only decompose the held-out TV from the original's per-step logs (exp4 raw_data.csv files)")
    ap.add_argument("--defects", type=Path, default=None, metavar="RAW_DIR",
                    help="only count the reference run's defective tasks per cell in the original's per-step logs")
    ap.add_argument("--recorder", type=Path, default=None, metavar="RAW_DIR",
                    help="only count per cell the tasks whose first decision step the original's recorder caught")
    ap.add_argument("--write", action="store_true",
                    help="with --defects / --recorder: write them as the package's fabric_jax/fidelity/data/"
                         "sim_exp4_defects.json / sim_exp4_recorder.json")
    ap.add_argument("--sim-key", type=int, default=0, help="the simulation study's PRNG key (default 0)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.recorder is not None:
        res = recorder(a.recorder)
        out = Path("fabric_jax/fidelity/data/sim_exp4_recorder.json") if a.write else Path(
            a.out or f"benchmarks/results/fidelity_recorder_{datetime.date.today().isoformat()}.json")
        out.write_text(json.dumps(res, indent=None, separators=(",", ":")).replace("],[", "],\n[") + "\n")
        n, f = np.asarray(res["tasks"]), np.asarray(res["first_recorded"])
        for i, p in enumerate(res["policy_names"]):
            if n[i].sum():
                print(f"  {p}: first step recorded in {f[i].sum()} of {n[i].sum()} tasks ({f[i].sum() / n[i].sum():.3f})")
        print(f"wrote {out}")
        return res
    if a.defects is not None:
        res = defects(a.defects)
        out = Path("fabric_jax/fidelity/data/sim_exp4_defects.json") if a.write else Path(
            a.out or f"benchmarks/results/fidelity_defects_{datetime.date.today().isoformat()}.json")
        out.write_text(json.dumps(res, indent=None, separators=(",", ":")).replace("],[", "],\n[") + "\n")
        bad = np.asarray(res["defective"])
        print(f"{len(res['tasks'])} defective tasks of {int(np.sum(res['logged']))} logged ({res['rule']}); "
              f"wrote {out}")
        for i, j in np.argwhere(bad > 0):
            print(f"  {res['policy_names'][i]} x {res['type_names'][j]}: {bad[i, j]} of {res['logged'][i][j]}")
        return res
    if a.decompose is not None:
        t0, c0 = time.perf_counter(), time.process_time()
        res = decompose(a.decompose)
        res.update(date=datetime.date.today().isoformat(), wall_s=time.perf_counter() - t0,
                   cpu_s=time.process_time() - c0, loadavg=__import__("os").getloadavg())
        out = a.out or f"benchmarks/results/fidelity_decompose_{res['date']}.json"
        Path(out).write_text(json.dumps(_clean(res), indent=1))
        print(json.dumps(_clean({k: v for k, v in res.items() if k != "per_type"}), indent=1))
        for k, v in res["per_type"].items():
            print(f"  {k:36s} " + " ".join(f"{kk} {vv:.2f}" for kk, vv in v.items()))
        print("wrote", out)
        return

    from fabric_jax import fidelity
    from fabric_jax.fidelity.report import simulation_study_fidelity, target_table
    from fabric_jax.fidelity.short_term import paired_tests, short_term_rollouts, user_study_targets
    from fabric_jax.humans.model import HumanConfig, known_types
    from fabric_jax.models.library import user_study_apomdp
    from fabric_jax.models.pomdp import stack
    from fabric_jax.sim import controllers as ctl
    from fabric_jax.sim import study as st
    from fabric_jax.solvers.pbvi import PBVIConfig, solve_pomdp_batch

    dev = jax.devices()[0]
    res = dict(date=datetime.date.today().isoformat(), device=str(dev.device_kind), platform=dev.platform,
               host=platform.node(), cpu_count=__import__("os").cpu_count(), jax=jax.__version__, args=vars(a),
               env=a.env if a.env != "calibrated" or fidelity.has_calibration() else "default (no calibration)")
    if a.env == "calibrated" and not fidelity.has_calibration():
        a.env = "default"
    # the pipeline's solver (conf/solver: upper fib), so the library is the one the calibration and stage measure
    pbvi = PBVIConfig(n_beliefs=a.n_beliefs, n_alphas=a.n_alphas, max_iter=a.max_iter, tol=0.01, upper=a.upper)
    hc = HumanConfig(temperature=0.5, epsilon=0.0)  # the pipeline's humans defaults
    sim = S = env = None
    if not a.no_sim:
        t = time.perf_counter()
        over = {k: v for k, v in dict(horizon=a.human_horizon, temperature=a.human_temperature,
                                      epsilon=a.human_epsilon, leaf=a.human_leaf,
                                      belief_weight=a.human_belief_weight).items() if v is not None}
        if a.sampler_min_without_taskrobot is not None:
            over["sampler_min_without_taskrobot"] = a.sampler_min_without_taskrobot == "true"
        if a.takeover_ends is not None:
            over["takeover_ends_on_human_success"] = a.takeover_ends == "true"
        if a.logged_actions is not None:
            over["action_prior"] = None if a.logged_actions == "none" else float(a.logged_actions)
        if a.sensing_rules is not None:
            over["sensing_rules"] = tuple(r for r in a.sensing_rules.split(",") if r and r != "none")
        shc = st.simulation_human_config(**over)  # the original's sampler; the study's action model unless given
        res["simulation_humans"] = dict(temperature=shc.temperature, epsilon=shc.epsilon, horizon=shc.horizon,
                                        leaf=shc.leaf, belief_weight=shc.belief_weight,
                                        sampler_min_without_taskrobot=shc.rules.sampler_min_without_taskrobot,
                                        sensing_rules=list(st.sensing_rules_of(shc.rules)),
                                        takeover_ends_on_human_success=shc.rules.takeover_ends_on_human_success,
                                        action_prior=shc.action_prior)
        S = st.simulation_study(n_tasks=a.sim_tasks, max_steps=a.max_steps, backend=a.backend, pbvi_config=pbvi,
                                human_config=shc)
        res["solve_simulation_library_s"] = time.perf_counter() - t
        env = _env(a.env, S.scenario, "simulation_study")
        t = time.perf_counter()
        sim = simulation_study_fidelity(jax.random.PRNGKey(a.sim_key), S, env, n_seeds=a.sim_seeds)
        res["simulation_study_s"] = time.perf_counter() - t
        res["simulation_study"] = {k: v for k, v in sim.items()
                                   if k not in ("histograms", "mu", "tv_cells", "fit_mask")}
    user = None
    if not a.no_user:
        from fabric_jax.sim.tasks import default_task_config

        tc = default_task_config().replace(give_up_fails=bool(a.give_up_fails))
        sc = st.user_study_scenario(n_tasks=a.short_tasks, max_steps=a.short_max_steps, backend=a.backend,
                                    human_config=hc,
                                    task_config=tc)
        m = user_study_apomdp()
        t = time.perf_counter()
        pol = jax.tree_util.tree_map(lambda x: x[0], solve_pomdp_batch(stack([m]), pbvi, jax.random.PRNGKey(0)))
        res["solve_user_study_s"] = time.perf_counter() - t
        rp = ctl.make_robot_policy(ctl.APOMDP, m, pol)
        kt = known_types()
        t = time.perf_counter()
        table = short_term_rollouts(jax.random.PRNGKey(1), rp, None, np.asarray(kt.traits), sc,
                                    n_seeds=a.short_seeds, type_names=kt.names, env_params=_env(a.env, sc, "user_study"))
        res["short_term_s"] = time.perf_counter() - t
        user = user_study_targets(table)
        res["user_study"] = dict(
            targets=user, means=table.drop(columns=["type", "type_id", "seed", "task"]).groupby("controller")
            .mean().to_dict(orient="index"),
            paired=paired_tests(table).to_dict(orient="records"))
    tt = target_table(sim, user)
    res["targets"] = tt.to_dict(orient="records")
    if a.settings and S is not None:
        from fabric_jax.fidelity.calibration import ParamSpace, sobol_points
        from pipelines.fidelity_conf import DEFAULT_BOUNDS

        space = ParamSpace.from_bounds(DEFAULT_BOUNDS)
        import dataclasses

        sc_s = dataclasses.replace(S.scenario, n_tasks=a.settings_tasks)
        batch = space.batch(env, sobol_points(a.settings, space.dim, seed=0))
        one = space.batch(env, sobol_points(a.chunk, space.dim, seed=1))
        t = time.perf_counter()
        st.run_study(jax.random.PRNGKey(2), S.robot_policies, S.humans, sc_s, one, n_seeds=1, chunk=a.chunk)
        first = time.perf_counter() - t
        t = time.perf_counter()
        st.run_study(jax.random.PRNGKey(2), S.robot_policies, S.humans, sc_s, batch, n_seeds=1, chunk=a.chunk)
        dt = time.perf_counter() - t
        res["settings_batch"] = dict(n_settings=a.settings, chunk=a.chunk, tasks=a.settings_tasks,
                                     pairs=len(S.policy_names) * len(S.type_names), first_chunk_s=first,
                                     run_s=dt, settings_per_s=a.settings / dt)
    out = a.out or f"benchmarks/results/fidelity_{dev.platform}_{res['date']}.json"
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(_clean(res), indent=1, default=str))
    print(tt[["setting", "target", "ours", "original", "met"]].to_string(index=False))
    for k in ("solve_simulation_library_s", "simulation_study_s", "short_term_s"):
        if k in res:
            print(f"{k}: {res[k]:.1f}")
    if "settings_batch" in res:
        print("settings batch:", res["settings_batch"])
    print("wrote", out)


if __name__ == "__main__":
    main()
