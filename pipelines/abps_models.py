"""Stage ``abps_models``: the ABPS performance and observation models.

Every (library policy, known human type) pair is rolled out over ``abps.n_tasks``
sequential tasks (paper scale 20 × 16 × 90) and the models are fitted from the logs.

Writes ``models.npz`` (``fabric_jax.abps.store.ABPSModels``: mu, sigma [n_types, n_policies], obs_log_probs
[n_policies, n_types, n_codes], optional ECDF samples/counts, type and policy names), ``performance.parquet``,
``tasks.parquet`` (one row per (pair, task)) and ``steps.parquet`` (the step table of
the first ``STEP_PAIRS`` pairs, the input of ``pipelines.fit``) and ``rollouts.mcap`` (the first
``sim.record_pairs`` pairs, step by step, for Foxglove; ``sim.recording.read_recording`` reads it back);
with ``sim.backend=mjx`` also ``event_world.json`` (``EVENT_WORLD``: the world's EnvParams with the event
backend's durations, belt wait and placement rates fitted to this grid's MJX logs, ``sim.params.fit_event_world``),
the world of ``abps.evaluation=event_mjx``.
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd

from pipelines import common, engine
from pipelines.app import entry

log = logging.getLogger("fabric_jax.pipeline")

STEP_PAIRS = 64  # pairs whose full step table is kept
EVENT_WORLD = "event_world.json"  # with sim.backend=mjx: the event backend's world fitted to this grid's MJX logs


@engine.register("abps_models", sections=("abps", "sim", "humans.temperature", "humans.epsilon",
                                          "humans.responsive", "seed"), upstream=("humans", "library"))
def compute(ctx: engine.StageContext) -> dict:
    from fabric_jax.abps.store import ABPSModels, load_library, save_abps_models
    from fabric_jax.abps.tables import step_table

    cfg, ac = ctx.cfg, ctx.cfg.abps
    lib = load_library(ctx.inputs["library"] / "library.npz")
    traits, names, _ = common.read_types(ctx.inputs["humans"], kind="known")
    if len(names) == 0:
        traits, names, _ = common.read_types(ctx.inputs["humans"])
    humans = traits
    if str(cfg.sim.get("setting", "user_study")) == "simulation_study":  # the 10 published POMDPX types
        from fabric_jax.humans.model import traits_from_name
        from fabric_jax.sim.study import simulation_types

        humans, tnames = simulation_types(common.human_config(cfg))
        names = list(tnames)
        traits = np.stack([traits_from_name(n) for n in names]).astype(np.float32)
    n_pairs = lib.n_policies * len(names)
    sc = common.scenario(cfg, n_tasks=int(ac.n_tasks))
    with common.progress(ctx, n_pairs * int(ac.n_tasks), "abps_models: tasks simulated") as bar:
        perf, obs, tt, (steps, tasks) = common.train_fn()(
            common.stage_key(cfg, "abps_models"), lib, humans, scenario=sc, n_tasks=int(ac.n_tasks),
            perf_kind=str(ac.performance), obs_code=str(ac.obs_code), smoothing=float(ac.smoothing),
            return_logs=True, type_names=names,
            max_rounds=(int(ac.get("mjx_rounds", 0)) or None) if sc.backend == "mjx" else None)
        bar.update(n_pairs * int(ac.n_tasks))
    tt.to_parquet(ctx.out / "tasks.parquet")
    if sc.backend == "mjx":  # the event backend's stand-in for this MJX world (evaluate's abps.evaluation=event_mjx)
        from fabric_jax.sim.params import as_env_params, fit_event_world, save_env_params

        world, n_fit = fit_event_world(as_env_params(sc), steps, tasks)
        save_env_params(world, ctx.out / EVENT_WORLD, meta={
            "fit": "fabric_jax.sim.params.fit_event_world", "source": "abps_models MJX grid",
            "pairs": n_pairs, "tasks_per_pair": int(ac.n_tasks), "decision_steps": n_fit})

    mu, sigma = np.asarray(perf.mu), np.asarray(perf.sigma)
    ti, pi = np.meshgrid(np.arange(len(names)), np.arange(lib.n_policies), indexing="ij")
    pd.DataFrame({"policy_id": pi.ravel(), "policy": np.asarray(lib.names)[pi.ravel()], "type_id": ti.ravel(),
                  "type": np.asarray(names)[ti.ravel()], "mu": mu.ravel(), "sigma": sigma.ravel()}
                 ).to_parquet(ctx.out / "performance.parquet")
    save_abps_models(ctx.out / "models.npz", ABPSModels(
        mu=mu, sigma=sigma, obs_log_probs=np.asarray(obs.log_probs), type_names=tuple(names),
        policy_names=tuple(lib.names), traits=np.asarray(traits), kind=str(perf.kind), obs_code=str(ac.obs_code),
        samples=None if perf.samples is None else np.asarray(perf.samples),
        counts=None if perf.counts is None else np.asarray(perf.counts)))

    n_keep = min(STEP_PAIRS, n_pairs)
    sub = type(steps)(*[None if v is None else np.asarray(v)[:n_keep] for v in steps])
    pid = tt.groupby("pair").policy_id.first().to_numpy()[:n_keep]
    tid = tt.groupby("pair").type_id.first().to_numpy()[:n_keep]
    st = step_table(sub, ids={"policy_id": pid, "type_id": tid})
    st.to_parquet(ctx.out / "steps.parquet")
    n_rec = min(int(cfg.sim.get("record_pairs", 0)), n_keep)
    if n_rec > 0:
        from fabric_jax.sim.recording import record_rollout

        record_rollout(ctx.out / "rollouts.mcap", sub, pairs=np.arange(n_rec), ids={"policy_id": pid, "type_id": tid},
                       state_names=tuple(lib.models.states),
                       metadata={"policies": ",".join(lib.names), "types": ",".join(names)})

    best = mu.argmax(1)
    table = pd.DataFrame({"type": names, "best_policy": np.asarray(lib.names)[best], "mu_best": mu.max(1)})
    log.info("abps_models: %d policies x %d types x %d tasks", lib.n_policies, len(names), int(ac.n_tasks))
    return {"policies": lib.n_policies, "types": len(names), "tasks": int(len(tt)),
            "mean_utility": float(tt.utility.mean()), "steps_logged": int(len(st)),
            "best_policy_per_type": dict(zip(table.type, table.best_policy))}


main = entry(("abps_models",))

if __name__ == "__main__":
    main()
