"""Stage ``library``: the ABPS policy library.

Generated from the base A-POMDP (perturb N candidates, solve them in one batch, evaluate
against random humans, prune, merge near-duplicates down to K; ``base`` and ``reactive``
always kept), or given as POMDPX robot models (``library.policy_files``).

Writes ``library.npz`` (stacked models, policies, kinds, names; ``fabric_jax.abps.store.load_library``)
and ``report.parquet`` (one row per candidate: mean utility, bounds, pruned/cluster/medoid, why).
"""

from __future__ import annotations

import logging

import numpy as np

from pipelines import common, engine
from pipelines.app import entry

log = logging.getLogger("fabric_jax.pipeline")


@engine.register("library", sections=("model", "solver", "library", "sim", "humans.temperature",
                                      "humans.epsilon", "humans.responsive", "seed"))
def compute(ctx: engine.StageContext) -> dict:
    from fabric_jax.abps.library import generate_library, library_from_files
    from fabric_jax.abps.store import save_library

    cfg, lc = ctx.cfg, ctx.cfg.library
    key = common.stage_key(cfg, "library")
    if lc.policy_files:
        with common.progress(ctx, len(lc.policy_files), "library: solving given models") as bar:
            lib = library_from_files(list(lc.policy_files), pbvi_config=common.pbvi_config(cfg), key=key,
                                    solve_fn=common.solve_fn(cfg), reactive_rules=str(lc.reactive_rules),
                                    reactive_time_limit=float(lc.reactive_time_limit))
            bar.update(len(lc.policy_files))
    else:
        base = common.base_model(cfg)
        with common.progress(ctx, int(lc.n_candidates) + 1, "library: candidates solved and evaluated") as bar:
            lib = generate_library(
                key, base, n_candidates=int(lc.n_candidates), concentration=float(lc.concentration),
                n_eval_humans=int(lc.n_eval_humans), eval_tasks=int(lc.eval_tasks),
                prune_fraction=float(lc.prune_fraction), k=int(lc.k), cluster=str(lc.cluster),
                pbvi_config=common.pbvi_config(cfg), scenario=common.scenario(cfg, n_tasks=int(lc.eval_tasks)),
                include_reactive=bool(lc.include_reactive), solve_fn=common.solve_fn(cfg),
                reactive_time_limit=float(lc.reactive_time_limit), reactive_rules=str(lc.reactive_rules),
                evaluation=str(lc.get("evaluation", "sim")), side_by_side=bool(lc.get("side_by_side", False)),
                calibration_one_round=bool(lc.get("calibration_one_round", False)),
                return_info=True)
            lib, ev_info = lib
            bar.update(int(lc.n_candidates) + 1)
        log.info("library: candidates evaluated (%s)", ", ".join(
            f"{k}={ev_info[k]:.1f}" if k.endswith("_s") else f"{k}={ev_info[k]}"
            for k in ("evaluation", "backend", "method", "tasks", "rounds", "dependent_ticks", "calibration_steps",
                      "solve_s", "calibration_s", "evaluation_s") if k in ev_info))
    save_library(ctx.out / "library.npz", lib)
    lib.report.to_parquet(ctx.out / "report.parquet")
    lower = np.asarray(lib.policies.lower, np.float64)
    upper = np.asarray(lib.policies.upper, np.float64)
    gap = np.where(np.asarray(lib.kinds) == 0, (upper - lower) / np.maximum(np.abs(lower), 1e-9), np.nan)
    log.info("library: %d entries %s", lib.n_policies, list(lib.names))
    out = {"entries": lib.n_policies, "names": list(lib.names), "candidates": int(len(lib.report)),
           "max_rel_gap": float(np.nanmax(gap)) if np.isfinite(gap).any() else None}
    if not lc.policy_files:
        out["evaluation"] = {k: v for k, v in ev_info.items() if k not in ("round_s", "tasks_run", "widths")}
    return out


main = entry(("library",))

if __name__ == "__main__":
    main()
