"""Stage ``evaluate``: closed-loop evaluation of ABPS and its baselines, and short-term adaptation.

Scenarios (``scenario``): the known types switching every ``switch_every`` tasks (always),
unknown humans from trait space (``scenario.unknown``) and a drifting human
(``scenario.drift``); with ``abps.within_task`` the known scenario is also run with policy
changes at subtask boundaries, beside its subtask-by-subtask control without them.

Writes ``evaluation.parquet`` (one row per (scenario, method, seed, task); columns in
``fabric_jax.abps.tables.EVALUATION_COLUMNS``), ``short_term.parquet`` (proactive A-POMDP vs
reactive vs human alone, per (controller, type, seed, task)) and ``regret.parquet`` (mean
regret and utility per scenario and method).
"""

from __future__ import annotations

import logging

import pandas as pd

from pipelines import common, engine
from pipelines.app import entry

log = logging.getLogger("fabric_jax.pipeline")


def scenarios(cfg) -> list[tuple[str, dict]]:
    """(label, EvalScenario fields) for every scenario the config asks for."""
    sc, ac = cfg.scenario, cfg.abps
    base = dict(n_tasks=int(sc.n_tasks), switch_every=int(sc.switch_every), hazard=float(ac.hazard),
                order=tuple(sc.types) if sc.order == "given" else "random")
    out = [("known", dict(base, kind="known"))]
    if ac.within_task:
        out += [("known/segmented", dict(base, kind="known", segmented=True)),
                ("known/within-task", dict(base, kind="known", within_task=True))]
    if sc.unknown:
        out.append(("unknown", dict(base, kind="unknown")))
    if sc.drift:
        out.append(("drift", dict(base, kind="drift")))
    return out


def world(cfg, abps_models_dir):
    """(simulation Scenario, EnvParams) the evaluation runs in: ``sim`` as configured, or with
    ``abps.evaluation=event_mjx`` the event backend in the world the abps_models stage fitted to its MJX grid."""
    import dataclasses

    from fabric_jax.sim.params import load_env_params
    from pipelines.abps_models import EVENT_WORLD

    sim = common.scenario(cfg, n_tasks=1)
    ev = common.event_params(cfg)
    if str(cfg.abps.get("evaluation", "sim")) == "event_mjx":
        path = abps_models_dir / EVENT_WORLD
        if not path.exists():
            raise ValueError(f"abps.evaluation=event_mjx: {path} is missing (the abps_models stage writes it only "
                             f"with sim.backend=mjx; this run has sim.backend={cfg.sim.backend})")
        sim, ev = dataclasses.replace(sim, backend="event"), load_env_params(path, base=ev)
    return sim, ev


@engine.register("evaluate", sections=("scenario", "abps", "sim", "humans.temperature", "humans.epsilon",
                                       "humans.responsive", "seed"), upstream=("humans", "library", "abps_models"))
def compute(ctx: engine.StageContext) -> dict:
    import jax

    from fabric_jax.abps.evaluate import EvalScenario, evaluate, short_term
    from fabric_jax.abps.store import load_abps_models, load_library

    cfg = ctx.cfg
    if cfg.scenario.order == "given" and not cfg.scenario.types:
        raise ValueError("scenario.order=given needs scenario.types (a list of type names)")
    lib = load_library(ctx.inputs["library"] / "library.npz")
    m = load_abps_models(ctx.inputs["abps_models"] / "models.npz")
    perf, obs = m.performance(), m.observation()
    traits, names = m.traits, list(m.type_names)
    sim, ev = world(cfg, ctx.inputs["abps_models"])
    methods = list(cfg.abps.methods)
    n_seeds = int(cfg.scenario.n_seeds)
    key = common.stage_key(cfg, "evaluate")
    frames = []
    todo = scenarios(cfg)
    with common.progress(ctx, len(todo) + 1, "evaluate: scenarios") as bar:
        for i, (label, fields) in enumerate(todo):
            df = evaluate(jax.random.fold_in(key, i), lib, perf, obs, traits, names, EvalScenario(**fields),
                          methods=methods, n_seeds=n_seeds, sim_scenario=sim, event_params=ev)
            df["scenario"] = label
            frames.append(df)
            bar.update(1)
        st = short_term(jax.random.fold_in(key, 1000), lib, traits, names, n_tasks=int(cfg.scenario.short_term_tasks),
                        n_seeds=n_seeds, sim_scenario=sim, event_params=ev)
        bar.update(1)
    table = pd.concat(frames, ignore_index=True)
    table.to_parquet(ctx.out / "evaluation.parquet")
    st.to_parquet(ctx.out / "short_term.parquet")
    regret = (table.groupby(["scenario", "method"])[["regret", "regret_model", "utility", "success_rate"]]
              .mean().reset_index().sort_values(["scenario", "regret"]))
    regret.to_parquet(ctx.out / "regret.parquet")
    known = regret[regret.scenario == "known"].set_index("method")
    log.info("evaluate: mean regret (known types)\n%s", known[["regret", "utility"]].to_string())
    return {"rows": int(len(table)), "scenarios": [s for s, _ in todo], "methods": methods,
            "regret_known": {k: round(float(v), 4) for k, v in known.regret.items()},
            "table": regret.to_string(index=False, float_format=lambda v: f"{v:.3f}")}


main = entry(("evaluate",))

if __name__ == "__main__":
    main()
