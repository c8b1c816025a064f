"""``python -m pipelines.calibrate``: fit ``EnvParams`` so the simulation study matches the original's models.

The simulation study (the 14 published policies solved with ``solver``, the 10 published types, one package per
task, ``sim.backend``) is rolled out under every setting of a batch of ``EnvParams`` in one jitted, vmapped call
per chunk (``fabric_jax.sim.study.run_study``, common random numbers). Each setting is scored on the *fit* half
of the (policy, type) cells (a checkerboard, ``fabric_jax.fidelity.metrics.cell_split``) against the original's
``sim_exp4_7000t.mat`` models: mean TV distance of the 6-bit code histograms + ``w_rank`` (1 - Spearman of the
performance means) / 2 + ``w_mu`` |mu - mu_ref| / sd(mu_ref). The search (``calibration.calibrate``): rounds of
``n_samples`` Sobol points in a box shrinking around the best point, plus each round the minimiser of a
quadratic surrogate (optax). The search's ``final_top`` best settings and the base setting are then re-measured
with ``final_tasks`` x ``final_seeds``; the one shipped meets the ranking targets where one does, with the lowest
fit loss (``choose_final``), and is reported on the held-out half; ``calibrate.ship=start`` ships the start
instead (re-measured beside the search's best, whose figures the meta keeps).

Writes into ``<run dir>/calibrate/``: ``calibration.parquet`` (every setting tried: its point, parameter
values, round, loss and metrics), ``calibration.json`` (bounds, best values, fit and held-out metrics of the
best and of the base setting) and ``env_params.json`` (the fitted fields of the best setting, ``load_env_params``
on top of a setting's world). With ``calibrate.write_package=true`` they are also written as the package's
shipped calibration (``fabric_jax/fidelity/data/calibrated_env_params.json``) as the simulation study's own fields
(``settings.simulation_study``, ``write_package_calibration``); the file's shared fields, which the user study
loads on top of its world, are kept (``fabric_jax.sim.study.setting_env_params``). The search starts from the
simulation study's world without a calibration (the defaults and its hand-set departures).
"""

from __future__ import annotations

import json
import logging
import time

import numpy as np

from pipelines import common, engine
from pipelines.app import entry

log = logging.getLogger("fabric_jax.pipeline")


def _check(cfg) -> None:
    from pipelines.fidelity_conf import check

    problems = check(cfg)
    if problems:
        raise ValueError("invalid config: " + "; ".join(problems))


def base_params(cfg, scenario):
    """The setting the search starts from: the simulation study's world without a calibration
    (``setting_env_params(..., calibrated=False)``: the defaults and the setting's hand-set departures), or with
    the shipped calibration on top (``calibrate.start=calibrated``) or a calibration file's (``calibrate.start=
    <path>``, e.g. one fitted for other humans or another world)."""
    from fabric_jax.fidelity import calibrated_env_params, has_calibration
    from fabric_jax.sim import study as st

    base = st.setting_env_params("simulation_study", scenario, calibrated=False)
    if cfg.calibrate.start == "calibrated":
        if not has_calibration():
            raise ValueError("calibrate.start=calibrated: the package ships no calibration yet")
        base = calibrated_env_params(base, setting="simulation_study")  # its own fitted fields too
    elif cfg.calibrate.start != "default":  # a calibration file (the shipped file's format)
        base = calibrated_env_params(base, setting="simulation_study", path=str(cfg.calibrate.start))
    return base


def fitted_fields(params, space) -> dict:
    """The leaves of ``params`` that ``space`` sets, as a partial ``env_params_to_dict`` (a whole vector when one
    element is free): what the package's calibration overrides, every other field keeps the setting's world."""
    from fabric_jax.sim.params import env_params_to_dict

    full = env_params_to_dict(params)
    out: dict = {}
    for n in space.names:
        fields = n.split("[")[0].split(".")
        src, dst = full, out
        for f in fields[:-1]:
            src = src[f]
            dst = dst.setdefault(f, {})
        dst[fields[-1]] = src[fields[-1]]
    return out


#: Fitted fields that belong to the simulation study's physical setup (its belt and its decision timer), not to
#: both settings: the file keeps them under ``settings.simulation_study`` (the user study keeps its own world).
SETTING_SPECIFIC = ("event.wait_time", "same_action_timeout")


def write_calibration(path, params, space, meta, setting: str = "simulation_study",
                      setting_specific=SETTING_SPECIFIC) -> None:
    """Write the fitted fields of ``params`` as an EnvParams JSON (schema of ``save_env_params``; partial):
    ``params`` holds the fields shared by both settings, ``settings[setting]`` the ``setting_specific`` ones
    (read back by ``fabric_jax.fidelity.calibrated_env_params(base, setting)``)."""
    from pathlib import Path

    from fabric_jax.fidelity.calibration import ParamSpace
    from fabric_jax.sim.params import SCHEMA

    idx = [i for i, n in enumerate(space.names) if n not in setting_specific]
    own = [i for i, n in enumerate(space.names) if n in setting_specific]
    sub = lambda ii: ParamSpace(tuple(space.names[i] for i in ii), tuple(space.lo[i] for i in ii),  # noqa: E731
                                tuple(space.hi[i] for i in ii))
    blob = {"schema": SCHEMA, "meta": meta, "params": fitted_fields(params, sub(idx)) if idx else {}}
    if own:
        blob["settings"] = {setting: fitted_fields(params, sub(own))}
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(blob, indent=1, default=float) + "\n")
    tmp.replace(path)


def write_package_calibration(path, params, space, meta, setting: str = "simulation_study") -> None:
    """The package's shipped calibration after a fit of ``setting``: every fitted field goes under
    ``settings[setting]``, and the file's shared ``params`` (the other setting's world, the user study's) and its
    other settings stay as they were, their fit's meta kept as ``meta.shared_params_fit``. A fit of the simulation
    study's world is then that setting's own: re-fitting it for new simulation humans leaves the user study's world
    (and what was measured in it) unchanged. A missing file starts empty."""
    from pathlib import Path

    from fabric_jax.sim.params import SCHEMA

    path = Path(path)
    old = json.loads(path.read_text()) if path.is_file() else {"schema": SCHEMA, "meta": {}, "params": {}}
    if old.get("schema") != SCHEMA:
        raise ValueError(f"{path}: schema {old.get('schema')!r} (expected {SCHEMA!r})")
    own = fitted_fields(params, space)
    stray = sorted(_leaf_paths(old.get("params", {})) - _leaf_paths(own))
    if stray:
        raise ValueError(f"{path}: shared fields {stray} are not fitted here: {setting} would load them on top of "
                         f"the fitted world (fit them too, or remove them from the file's params)")
    prev = old.get("meta", {})
    shared_meta = prev.get("shared_params_fit", prev) if old.get("params") else None
    blob = {"schema": SCHEMA, "meta": dict(meta, fitted_setting=setting, shared_params_fit=shared_meta),
            "params": old.get("params", {}),
            "settings": dict(old.get("settings", {}), **{setting: own})}
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(blob, indent=1, default=float) + "\n")
    tmp.replace(path)


def _leaf_paths(d: dict, prefix: str = "") -> set:
    out = set()
    for k, v in d.items():
        out |= _leaf_paths(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k}
    return out


def run_calibration(cfg, key, log_fn=None) -> dict:
    """The calibration of ``cfg.calibrate`` (see the module doc). Returns dict(result, final, best, base, study)."""
    import jax

    from fabric_jax.fidelity.calibration import ParamSpace, calibrate, study_evaluator
    from fabric_jax.fidelity.reference import reference_defects, reference_models
    from fabric_jax.sim import study as st

    c = cfg.calibrate
    t0 = time.perf_counter()
    # the original's humans (its sampler and action noise, st.simulation_human_config with calibrate.humans'
    # overrides), whatever cfg.humans says
    S = st.simulation_study(n_tasks=int(c.n_tasks), max_steps=int(c.max_steps), backend=str(cfg.sim.backend),
                            pbvi_config=common.pbvi_config(cfg), human_config=fit_humans(c))
    t_solve = time.perf_counter() - t0
    ref = reference_models()
    base = base_params(cfg, S.scenario)
    from omegaconf import OmegaConf

    space = ParamSpace.from_bounds(OmegaConf.to_container(c.bounds, resolve=True) if OmegaConf.is_config(c.bounds)
                                   else dict(c.bounds))
    space.check(base)
    k_search, k_final = jax.random.split(key)
    clean = reference_defects().clean_mask(S.policy_names, S.type_names) if bool(c.get("skip_defective", True)) \
        else None
    weights = dict(w_rank=float(c.w_rank), w_mu=float(c.w_mu), w_order=float(c.get("w_order", 0.0)), clean_mask=clean)
    ev = study_evaluator(k_search, S, ref, space, base, n_seeds=int(c.n_seeds), chunk=int(c.chunk), **weights)
    t0 = time.perf_counter()
    res = calibrate(ev, space, base, n_samples=int(c.n_samples), n_rounds=int(c.n_rounds), shrink=float(c.shrink),
                    surrogate=bool(c.surrogate), seed=int(cfg.seed), log=log_fn)
    t_search = time.perf_counter() - t0
    # re-measure the best and the base settings with more packages and fresh keys
    import dataclasses

    S_final = dataclasses.replace(S, scenario=dataclasses.replace(S.scenario, n_tasks=int(c.final_tasks)))
    fin = study_evaluator(k_final, S_final, ref, space, base, n_seeds=int(c.final_seeds), chunk=2, **weights)
    cands = _top_points(res, space, int(c.get("final_top", 1)))
    final = fin(np.stack(cands + [space.to_unit(base)]))
    final.index = ["best"] + [f"top{i}" for i in range(2, len(cands) + 1)] + ["base"]
    chosen = "base" if str(c.get("ship", "choice")) == "start" else choose_final(final)  # calibrate.ship
    best = base if chosen == "base" else space.apply(base, cands[list(final.index).index(chosen)])
    return dict(result=res, final=final, best=best, base=base, study=S, space=space, chosen=chosen,
                seconds=dict(solve=t_solve, search=t_search), n_settings=int(len(res.history)))


def _top_points(res, space, k: int) -> list:
    """The search's ``k`` best distinct unit points by loss, its best first."""
    cols = [f"u_{i}" for i in range(space.dim)]
    out = [np.asarray(res.best_u, float)]
    for u in res.history.sort_values("loss")[cols].to_numpy(float):
        if len(out) >= k:
            break
        if not any(np.allclose(u, v) for v in out):
            out.append(u)
    return out


#: The final re-measure's columns of the simulation study's ranking targets (``fidelity.metrics.TARGETS_SIMULATION``
#: but the held-out TV, which the split keeps out of every choice): metric -> column.
RANKING_COLUMNS = {"spearman": "spearman_all", "reactive_best_types": "reactive_best_types",
                   "base_minus_random": "base_minus_random", "type_separation": "type_separation"}


def ranking_targets_met(final):
    """Int per row of ``final``: how many ranking targets of the simulation study it meets (a target whose column
    is absent counts as met)."""
    import operator

    from fabric_jax.fidelity.metrics import TARGETS_SIMULATION

    n = np.zeros(len(final), int)
    ops = {"<=": operator.le, ">=": operator.ge}
    for key, op, thr in TARGETS_SIMULATION:
        col = RANKING_COLUMNS.get(key)
        if col is None:
            continue
        n += ops[op](final[col].to_numpy(float), float(thr)) if col in final.columns else 1
    return n


def meets_ranking_targets(final):
    """Bool per row of ``final``: every ranking target of the simulation study met (``ranking_targets_met``)."""
    from fabric_jax.fidelity.metrics import TARGETS_SIMULATION

    return ranking_targets_met(final) == sum(k in RANKING_COLUMNS for k, _, _ in TARGETS_SIMULATION)


def choose_final(final) -> str:
    """The row of ``final`` (rows: the search's best candidates and "base", the start; columns: loss and the final
    metrics) to ship: the one meeting the most ranking targets of the simulation study (``ranking_targets_met``:
    Spearman of the 10 x 14 means, reactive-best types, base - random, type separation; never the held-out TV),
    then the lowest fit loss re-measured at the final size (the search ranks settings on few packages, so its
    best can be noise, and its loss does not hold the rankings). The start is always a candidate: the shipped fit
    is never worse than it on the fit loss unless it meets more ranking targets."""
    loss = final["loss"].to_numpy(float)
    if not np.all(np.isfinite(loss)):
        raise ValueError(f"calibrate: final fit loss not finite ({dict(zip(final.index, loss))})")
    met = ranking_targets_met(final)
    names = list(final.index)
    i = min(range(len(names)), key=lambda j: (-met[j], loss[j], names[j] == "base"))  # a tie ships the search's
    return str(names[i])


@engine.register("calibrate", sections=("seed", "calibrate", "solver", "humans", "sim"))
def compute(ctx: engine.StageContext) -> dict:
    import jax

    from fabric_jax import fidelity
    from fabric_jax.sim.params import env_params_to_dict

    cfg = ctx.cfg
    _check(cfg)
    out = run_calibration(cfg, jax.random.PRNGKey(int(cfg.seed)), log_fn=log.info)
    res, final, space = out["result"], out["final"], out["space"]
    res.history.to_parquet(ctx.out / "calibration.parquet")
    fin = {k: {c: (float(v) if np.isscalar(v) else v) for c, v in row.items()} for k, row in
           final.to_dict(orient="index").items()}
    meta = dict(fit="python -m pipelines.calibrate", reference="sim_exp4_7000t (cangorur/human_robot_collaboration, "
                "GPL-3.0)", fit_cells="checkerboard (p + t even)" + (", less the reference's defective cells" if bool(
                cfg.calibrate.get("skip_defective", True)) else ""), loss=f"tv_fit + {cfg.calibrate.w_rank} (1 - "
                f"spearman_fit) / 2 + {cfg.calibrate.w_mu} mu_err_fit + {cfg.calibrate.get('w_order', 0.0)} order", n_settings=out["n_settings"],
                backend=str(cfg.sim.backend), date=time.strftime("%Y-%m-%d"),
                best_final=fin["best" if out["chosen"] == "base" else out["chosen"]],
                base_final=fin["base"], chosen=out["chosen"], final_candidates=fin, humans=_humans_meta(cfg.calibrate),
                reactive=dict(_study().SIM_REACTIVE), recorder=RECORDER_META,
                ship=str(cfg.calibrate.get("ship", "choice")), start=start_record(cfg.calibrate.start),
                bounds={n: [lo, hi] for n, lo, hi in zip(space.names, space.lo, space.hi)})
    write_calibration(ctx.out / "env_params.json", out["best"], space, meta)
    doc = dict(meta, best_values={n: float(v) for n, v in zip(space.names, space.values(res.best_u))},
               base_values={n: float(v) for n, v in zip(space.names, space.values(space.to_unit(out["base"])))},
               seconds=out["seconds"], env_params=env_params_to_dict(out["best"]))
    (ctx.out / "calibration.json").write_text(json.dumps(doc, indent=1, default=float))
    if bool(cfg.calibrate.write_package):
        from pathlib import Path

        target = Path(str(fidelity.calibrated_file()))
        write_package_calibration(target, out["best"], space, meta)
        log.info("calibrate: wrote the package's calibration %s", target)
    b, z = fin[out["chosen"]], fin["base"]
    log.info("calibrate: %d settings; shipped %s; held-out TV %.3f (base %.3f), Spearman all %.2f (base %.2f)",
             out["n_settings"], out["chosen"], b["tv_heldout"], z["tv_heldout"], b["spearman_all"], z["spearman_all"])
    return {"settings": out["n_settings"], "tv_heldout": round(b["tv_heldout"], 4),
            "tv_heldout_base": round(z["tv_heldout"], 4), "spearman": round(b["spearman_all"], 3),
            "spearman_base": round(z["spearman_all"], 3), "loss": round(b["loss"], 4),
            "search_s": round(out["seconds"]["search"], 1), "package": bool(cfg.calibrate.write_package),
            "chosen": out["chosen"]}


#: How the fit measured the original's observation model: each task's first step recorded at the original
#: recorder's rate (``fidelity.calibration.first_step_rates``); calibrations without it in their meta were not.
RECORDER_META = "first step at fidelity.calibration.first_step_rates"


def _study():
    from fabric_jax.sim import study as st

    return st


def start_record(start) -> str:
    """``calibrate.start`` as the calibration's meta records it: default / calibrated as they are, a file by its
    path relative to the repository (its name when outside it), so the record does not name this machine's
    checkout."""
    from pathlib import Path

    s = str(start)
    if s in ("default", "calibrated"):
        return s
    root = Path(__file__).resolve().parents[1]
    p = Path(s).resolve()
    try:
        return p.relative_to(root).as_posix()
    except ValueError:
        return p.name


def fit_humans(c):
    """The humans a calibration is fitted for: ``sim.study.simulation_human_config`` with ``c.humans``' overrides
    (``calibrate.humans``; keys ``pipelines.fidelity_conf.HUMAN_KEYS``)."""
    from omegaconf import OmegaConf

    from fabric_jax.sim import study as st

    over = c.get("humans") or {}
    over = OmegaConf.to_container(over, resolve=True) if OmegaConf.is_config(over) else dict(over)
    if over.get("sensing_rules") is not None:
        over["sensing_rules"] = tuple(over["sensing_rules"])
    return st.simulation_human_config(**over)


def _humans_meta(c) -> dict:
    """The simulation study's humans the fit was made for (``fit_humans``), with the sensing rules they follow
    (``sim.study.sensing_rules_of``)."""
    from fabric_jax.sim import study as st

    h = fit_humans(c)
    return dict(temperature=h.temperature, epsilon=h.epsilon, horizon=h.horizon, leaf=h.leaf,
                belief_weight=h.belief_weight, sampler="MC_SAMPLER_RULES", fatigue=h.fatigue,
                sampler_min_without_taskrobot=h.rules.sampler_min_without_taskrobot,
                sensing_rules=list(st.sensing_rules_of(h.rules)),
                takeover_ends_on_human_success=h.rules.takeover_ends_on_human_success, action_prior=h.action_prior)


main = entry(("calibrate",))

if __name__ == "__main__":
    main()
