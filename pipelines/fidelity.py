"""Stage ``fidelity``: ours vs the original, every target of issue 14 marked met or not.

- Simulation study (``fidelity.simulation``): the 14 published policies (solved with ``solver``) and the 10
  published types, one package per task, ``fidelity.sim_tasks`` x ``fidelity.sim_seeds`` per (policy, type),
  compared with the original's trained models (``fabric_jax.fidelity.reference``): code-histogram distance per
  cell (held-out half), Spearman of the performance means, best policy per type, base vs random selection,
  type separation.
- User study (the run's setting): the run library's ``base`` A-POMDP (proactive) and ``reactive`` entry vs the
  human alone against the 16 known types, ``fidelity.short_term_tasks`` x ``fidelity.short_term_seeds``, common
  random numbers, paired Wilcoxon / t tests per (type, seed).

Both run on ``fidelity.backend`` (default ``sim.backend``). The world is ``fidelity.env_params`` (an EnvParams
JSON) if given, else the package's shipped calibration if any, else the defaults. Writes ``fidelity.parquet`` (one row per target: ours, original, threshold, met),
``fidelity.json`` (the same plus every metric), ``per_type.parquet`` (simulation study per type),
``short_term.parquet`` (per controller, type, seed, task) and ``paired.parquet`` (the paired tests).
"""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np

from pipelines import common, engine
from pipelines.app import entry

log = logging.getLogger("fabric_jax.pipeline")


def env_params_for(cfg, scenario, setting: str):
    """(EnvParams, source text) of the world the fidelity stage measures in ``setting``: the setting's world
    (``setting_env_params``: defaults, hand-set departures, the shipped calibration if any), or
    ``fidelity.env_params`` on top of the uncalibrated setting's world."""
    from fabric_jax import fidelity
    from fabric_jax.sim import study as st
    from fabric_jax.sim.params import load_env_params

    if cfg.fidelity.get("env_params"):
        base = st.setting_env_params(setting, scenario, calibrated=False)
        return load_env_params(cfg.fidelity.env_params, base=base), str(cfg.fidelity.env_params)
    base = st.setting_env_params(setting, scenario, calibrated=False)
    if fidelity.has_calibration():
        return fidelity.calibrated_env_params(base, setting=setting), "shipped calibration"
    return base, "setting defaults (no calibration shipped)"


@engine.register("fidelity", sections=("seed", "fidelity", "solver", "humans", "sim", "model"),
                 upstream=("library",))
def compute(ctx: engine.StageContext) -> dict:
    import jax

    from fabric_jax.abps.store import load_library
    from fabric_jax.fidelity.report import per_type_table, simulation_study_fidelity, target_table
    from fabric_jax.fidelity.short_term import paired_tests, short_term_rollouts, user_study_targets
    from fabric_jax.humans.model import known_types
    from fabric_jax.sim import controllers as ctl
    from fabric_jax.sim import study as st
    from fabric_jax.struct import take
    from pipelines.fidelity_conf import check

    cfg, f = ctx.cfg, ctx.cfg.fidelity
    problems = check(cfg)
    if problems:
        raise ValueError("invalid config: " + "; ".join(problems))
    key = jax.random.PRNGKey(int(cfg.seed))
    k_sim, k_user = jax.random.split(key)
    doc, sim = {}, None
    backend = str(f.get("backend") or cfg.sim.backend)
    if bool(f.simulation):
        S = st.simulation_study(n_tasks=int(f.sim_tasks), max_steps=int(f.max_steps), backend=backend,
                                pbvi_config=common.pbvi_config(cfg),
                                # the study's own humans (the original's sampler and noise) unless this run is it
                                human_config=common.human_config(cfg)
                                if str(cfg.sim.setting) == "simulation_study" else None)
        env, src = env_params_for(cfg, S.scenario, "simulation_study")
        sim = simulation_study_fidelity(k_sim, S, env, n_seeds=int(f.sim_seeds))
        per_type_table(sim).to_parquet(ctx.out / "per_type.parquet")
        doc["simulation_study"] = {k: v for k, v in sim.items() if k not in ("histograms", "mu")}
        doc["simulation_study"]["env_params"] = src
        np.savez(ctx.out / "simulation_cells.npz", histograms=sim["histograms"], mu=sim["mu"])
    lib = load_library(ctx.inputs["library"] / "library.npz")
    if "base" not in lib.names:
        raise ValueError(f"fidelity: the library has no 'base' entry (entries: {list(lib.names)})")
    reactive = take(lib.robot_policies, lib.index("reactive")) if "reactive" in lib.names else None
    if reactive is not None and int(np.asarray(reactive.kind)) != ctl.REACTIVE:
        reactive = None
    sc = dataclasses.replace(common.scenario(cfg, n_tasks=int(f.short_term_tasks)), backend=backend)
    env_u, src_u = env_params_for(cfg, sc, getattr(sc, "setting", "user_study"))
    kt = known_types()
    base = take(lib.robot_policies, lib.index("base"))  # indexed on the host: no eager gather per leaf
    table = short_term_rollouts(k_user, base, reactive, np.asarray(kt.traits), sc, n_seeds=int(f.short_term_seeds),
                                type_names=kt.names, env_params=env_u)
    table.to_parquet(ctx.out / "short_term.parquet")
    pairs = [paired_tests(table, "proactive", "reactive"), paired_tests(table, "proactive", "alone"),
             paired_tests(table, "reactive", "alone")]
    import pandas as pd

    paired = pd.concat(pairs, ignore_index=True)
    paired.to_parquet(ctx.out / "paired.parquet")
    user = user_study_targets(table)
    doc["user_study"] = dict(targets=user, env_params=src_u,
                             means=table.groupby("controller")[[c for c in table.columns if c not in
                                                               ("controller", "type", "type_id", "seed", "task")]]
                             .mean().to_dict(orient="index"))
    tt = target_table(sim, user)
    tt.to_parquet(ctx.out / "fidelity.parquet")
    doc["targets"] = tt.to_dict(orient="records")
    (ctx.out / "fidelity.json").write_text(json.dumps(doc, indent=1, default=_json_default))
    met = int(tt.met.sum())
    log.info("fidelity: %d of %d targets met\n%s", met, len(tt),
             tt[["setting", "target", "ours", "original", "met"]].to_string(index=False))
    return {"targets_met": met, "targets": int(len(tt)),
            "not_met": [t for t, m in zip(tt.target, tt.met) if not m]}


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return str(o)


main = entry(("fidelity",))

if __name__ == "__main__":
    main()
