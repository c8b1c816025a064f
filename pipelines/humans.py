"""Stage ``humans``: the simulated human types, solved, with their behaviour statistics.

Writes ``types.parquet`` (name, kind, traits, VI convergence), ``humans.npz`` (traits, names)
and ``behaviour.parquet`` (per type, working alone: success, warnings, durations, action mix).
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd

from pipelines import common, engine
from pipelines.app import entry

log = logging.getLogger("fabric_jax.pipeline")


def build_types(cfg):
    """(traits (n, 4) float32, names, kinds) from the humans config."""
    from fabric_jax.humans.model import known_types, sample_types

    traits, names, kinds = [], [], []
    if cfg.humans.known:
        k = known_types()
        traits.append(np.asarray(k.traits))
        names += list(k.names)
        kinds += ["known"] * len(k.names)
    n_unknown = int(cfg.humans.n_unknown)
    if n_unknown:
        u = sample_types(common.stage_key(cfg, "humans"), n_unknown, distribution=str(cfg.humans.distribution),
                         a=float(cfg.humans.beta_a), b=float(cfg.humans.beta_b))
        traits.append(np.asarray(u.traits))
        names += [f"unknown-{i:03d}" for i in range(n_unknown)]
        kinds += ["unknown"] * n_unknown
    if cfg.humans.reference_types:
        raise ValueError("humans.reference_types: POMDPX human types are used through library.policy_files "
                         "training (abps), not in the trait-space humans stage")
    if not traits:
        raise ValueError("humans: no types (known: false and n_unknown: 0)")
    return np.concatenate(traits).astype(np.float32), names, kinds


@engine.register("humans", sections=("humans", "sim", "seed"))
def compute(ctx: engine.StageContext) -> dict:
    from fabric_jax.humans.model import make_params_batch

    cfg = ctx.cfg
    traits, names, kinds = build_types(cfg)
    with common.progress(ctx, 3, "humans: types solved, behaviour, likelihood") as bar:
        bar.set_postfix_str(f"solving {len(names)} types")
        params = make_params_batch(traits, config=common.human_config(cfg))
        bar.update(1)
        lik = _behaviour_and_likelihood(ctx, params, traits, names, kinds, bar)
    conv = np.asarray(params.vi_converged)
    own = lik[lik.true_type == lik.model_type]
    log.info("humans: %d types (%d known), VI converged for %d", len(names), kinds.count("known"), int(conv.sum()))
    return {"types": len(names), "known": kinds.count("known"), "unknown": kinds.count("unknown"),
            "vi_converged": int(conv.sum()), "likelihood_own_type_first": float((own["rank"] == 1).mean())}


def _behaviour_and_likelihood(ctx, params, traits, names, kinds, bar) -> pd.DataFrame:
    """Write types.parquet, humans.npz, behaviour.parquet and likelihood.parquet; returns the likelihood table."""
    from fabric_jax.models.library import base_apomdp
    from fabric_jax.sim import controllers as ctl
    from fabric_jax.sim.rollout import rollout
    from fabric_jax.abps.tables import task_table

    cfg = ctx.cfg
    conv = np.asarray(params.vi_converged)
    types = pd.DataFrame({"type_id": np.arange(len(names)), "name": names, "kind": kinds,
                          "expertise": traits[:, 0], "stamina": traits[:, 1], "attention": traits[:, 2],
                          "collaborativeness": traits[:, 3], "vi_converged": conv})
    types.to_parquet(ctx.out / "types.parquet")
    common.save_npz(ctx.out / "humans.npz", traits=traits, names=np.array(names), kinds=np.array(kinds))
    # behaviour of each type working alone (no robot)
    base = base_apomdp("user_study")
    import jax

    from fabric_jax.solvers.policy import Policy

    # built and stacked on the host: no eager zeros/stack programs to compile for a one-entry batch
    dummy = Policy(alphas=np.zeros((1, base.n_states), np.float32), actions=np.zeros((1,), np.int32),
                   valid=np.ones((1,), bool), lower=np.float32(0), upper=np.float32(0), iterations=np.int32(0),
                   converged=np.bool_(True))
    alone = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], ctl.make_robot_policy(ctl.NONE, base, dummy))
    sc = common.scenario(cfg, n_tasks=2)
    bar.set_postfix_str("behaviour rollouts")
    # in MJX the tasks side by side: no robot interferes, so one task's depth (the same logs)
    steps, tasks, ids = rollout(common.stage_key(cfg, "humans/behaviour"), alone, traits, sc, n_seeds=4,
                                event_params=common.event_params(cfg), side_by_side=sc.backend == "mjx")
    tt = task_table(tasks, {"policy_id": ids[0], "type_id": ids[1], "seed": ids[2]})
    ha = np.asarray(steps.human_action)
    valid = np.asarray(steps.valid)
    beh = tt.groupby("type_id")[["success_rate", "human_success_rate", "warnings", "duration", "n_steps"]].mean()
    from fabric_jax.humans.spec import HUMAN_ACTIONS

    tid = np.asarray(ids[1])
    for a, nm in enumerate(HUMAN_ACTIONS):
        frac = ((ha == a) & valid).reshape(len(tid), -1).sum(1) / np.maximum(valid.reshape(len(tid), -1).sum(1), 1)
        beh[f"frac_{nm}"] = pd.Series(frac).groupby(tid).mean()
    beh = beh.reset_index().merge(types[["type_id", "name", "kind"]], on="type_id")
    beh.to_parquet(ctx.out / "behaviour.parquet")
    bar.update(1)
    bar.set_postfix_str("likelihood matrix")
    lik = likelihood_table(cfg, params, names)
    lik.to_parquet(ctx.out / "likelihood.parquet")
    bar.update(1)
    return lik


def likelihood_table(cfg, params, names) -> pd.DataFrame:
    """Validation by likelihood: sequences of each type scored under every type's model.

    Long table (true_type, model_type, loglik = mean log-likelihood per sequence, rank of
    model_type among all models for the true type's sequences, 1 = most likely).
    """
    from fabric_jax.humans.likelihood import likelihood_matrix

    M, _ = likelihood_matrix(common.stage_key(cfg, "humans/likelihood"), params,
                             n_seq=int(cfg.humans.likelihood_episodes))
    M = np.asarray(M, np.float64)
    rank = (-M).argsort(1).argsort(1) + 1
    i, j = np.meshgrid(np.arange(len(names)), np.arange(len(names)), indexing="ij")
    nm = np.asarray(names)
    return pd.DataFrame({"true_type": nm[i.ravel()], "model_type": nm[j.ravel()], "loglik": M.ravel(),
                         "rank": rank.ravel()})


main = entry(("humans",))

if __name__ == "__main__":
    main()
