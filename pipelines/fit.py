"""Stage ``fit`` (``python -m pipelines.fit``): the base A-POMDP (and human types) fitted to logged interactions.

Inputs (``fit.inputs``): step tables (.parquet/.csv, schema of ``fabric_jax.learning.data``)
and MCAP recordings (runtime or simulator, ``fabric_jax.learning.mcap_input``). With no
inputs it reads this run's simulated step table ``abps_models/steps.parquet``; the stage
then depends on ``abps_models`` (its upstream is chosen from the config: see ``upstream``).

Writes ``model.pomdpx`` (``model.fitted=<run dir>/fit/model.pomdpx`` lets the library stage
start from it), ``model.json``, ``fit_report.parquet`` (one row per T/O row: table, action,
state, effective sample size before/after, largest change of the row; the log-likelihoods
before/after as columns) and, with ``fit.fit_types`` and tables that carry the raw
observation codes (``code9``) and robot actions, ``types.parquet`` (one row per logged human:
fitted traits, Laplace and grid standard deviations, log-likelihood, the true traits when
the humans stage of this run knows them).
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np
import pandas as pd

from pipelines import common, engine

log = logging.getLogger("fabric_jax.pipeline")

SECTIONS = ("model", "fit", "seed")
METHODS = ("supervised", "gradient", "em")


def upstream(cfg) -> tuple[str, ...]:
    """The stages ``fit`` reads: ``abps_models`` when ``fit.inputs`` is empty, else none."""
    return () if cfg.fit.get("inputs") else ("abps_models",)


def _read(path: Path):
    from fabric_jax.learning.data import read_table
    from fabric_jax.learning.mcap_input import table_from_mcap

    return table_from_mcap(path) if path.suffix.lower() == ".mcap" else read_table(path)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def compute(ctx: engine.StageContext) -> dict:
    import jax

    from fabric_jax.learning.data import sequences_from_table
    from fabric_jax.learning.sequences import concat_sequences, take
    from fabric_jax.learning.supervised import count_transitions, fit_supervised
    from fabric_jax.learning.unsupervised import expected_counts, fit_em, fit_gradient, sequence_loglik
    from fabric_jax.models.io import save_model
    from fabric_jax.models.library import write_model_json

    cfg, f = ctx.cfg, ctx.cfg.fit
    method = str(f.method)
    if method not in METHODS:
        raise ValueError(f"fit.method is {method!r} (expected one of {', '.join(METHODS)})")
    if not float(f.prior_strength) > 0:
        raise ValueError(f"fit.prior_strength is {f.prior_strength} (expected > 0)")
    if int(f.max_sequences) < 1:
        raise ValueError(f"fit.max_sequences is {f.max_sequences} (expected >= 1)")
    paths = [Path(p) for p in f.inputs] if f.inputs else [ctx.run_dir / "abps_models" / "steps.parquet"]
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"fit.inputs: {p}: no such file")
    base = common.base_model(cfg)
    tables = [_read(p) for p in paths]
    need_states = method == "supervised"
    seqs = concat_sequences([sequences_from_table(df, base, source=str(p), need_states=need_states)
                             for p, df in zip(paths, tables)])
    n_all = seqs.n
    if seqs.n > int(f.max_sequences):
        key = common.stage_key(cfg, "fit/subsample")
        idx = np.sort(np.asarray(jax.random.choice(key, seqs.n, (int(f.max_sequences),), replace=False)))
        seqs = take(seqs, idx)
    log.info("fit: %d sequences (%d steps) from %d file(s), method %s", seqs.n, seqs.n_steps, len(paths), method)

    s0 = float(np.asarray(sequence_loglik(base, seqs)).sum())
    if method == "supervised":
        res = fit_supervised(base, seqs, strength=float(f.prior_strength))
        model, ess_T, ess_O, iters = res.model, res.ess_T, res.ess_O, 1
        cT0, cO0 = count_transitions(seqs, base.n_states, base.n_actions, base.n_obs)
    else:
        if method == "gradient":
            res = fit_gradient(base, seqs, steps=int(f.steps), learning_rate=float(f.learning_rate))
        else:
            res = fit_em(base, seqs, iterations=int(f.em_iterations), prior=float(f.prior_strength))
        model, iters = res.model, res.iterations
        cT0, cO0 = expected_counts(model, seqs)
        prior = float(f.prior_strength) if method == "em" else 0.0
        ess_T, ess_O = prior + cT0.sum(-1), prior + cO0.sum(-1)
    s1 = float(np.asarray(sequence_loglik(model, seqs)).sum())
    n_steps = max(seqs.n_steps, 1)

    model = model.replace(name=f"{base.name or 'model'}+fit-{method}")
    save_model(model, ctx.out / "model.pomdpx")
    write_model_json(model, ctx.out / "model.json", source=", ".join(map(str, paths)),
                     description=f"{base.name or 'model'} fitted by {method} to {seqs.n} logged sequences")
    rows = []
    for tab, ess, new, old, cnt in (("T", ess_T, model.T, base.T, cT0), ("O", ess_O, model.O, base.O, cO0)):
        for a in range(base.n_actions):
            for s in range(base.n_states):
                rows.append(dict(table=tab, action=base.actions[a] if base.actions else str(a),
                                 state=base.states[s] if base.states else str(s), count=float(cnt[a, s].sum()),
                                 ess=float(ess[a, s]), max_change=float(np.abs(np.asarray(new)[a, s] - np.asarray(old)[a, s]).max())))
    rep = pd.DataFrame(rows)
    rep["method"] = method
    rep["loglik_before"] = s0 / n_steps
    rep["loglik_after"] = s1 / n_steps
    rep.to_parquet(ctx.out / "fit_report.parquet")
    summary = {"method": method, "files": [str(p) for p in paths], "file_sha256": [_sha(p) for p in paths],
               "sequences": seqs.n, "sequences_read": n_all, "steps": seqs.n_steps, "iterations": iters,
               "loglik_per_step_before": s0 / n_steps, "loglik_per_step_after": s1 / n_steps}
    if bool(f.fit_types):
        summary["types_fitted"] = _fit_types(ctx, tables, paths)
    log.info("fit: log-likelihood per step %.4f -> %.4f", s0 / n_steps, s1 / n_steps)
    return summary


def _fit_types(ctx, tables, paths) -> int:
    """types.parquet: one trait fit per logged human of the tables that carry code9 + robot_action."""
    from fabric_jax.learning.types import fit_types, type_data_from_table
    from fabric_jax.humans.spec import TRAITS

    truth = {}
    hz = ctx.run_dir / "humans" / "humans.npz"
    if hz.exists():
        z = common.load_npz(hz)
        truth = {i: (str(n), np.asarray(t)) for i, (n, t) in enumerate(zip(z["names"], z["traits"]))}
    todo = []  # (file, human id, data) of every logged human, fitted together below
    for p, df in zip(paths, tables):
        if not {"code9", "robot_action"} <= set(df.columns) or (df["code9"] < 0).any():
            log.info("fit: %s has no raw observation codes; no type fit", p)
            continue
        todo += [(p, df, hid, d) for hid, d in type_data_from_table(df, source=str(p)).items()]
    if not todo:
        return 0
    log.info("fit: human types of %d logged human(s), %d sequences", len(todo), sum(len(d["codes"]) for *_, d in todo))
    f = ctx.cfg.fit
    units = int(f.type_grid_points) ** 4 + int(f.type_steps) + 8  # grid points, refinement steps, curvature
    with common.progress(ctx, units, "fit: human types") as bar:
        def tick(done, total, phase):
            bar.set_total(total)
            bar.set_postfix_str(phase)
            bar.update(done - bar.n)

        fits = fit_types([d for *_, d in todo], config=common.human_config(ctx.cfg),
                         grid_points=int(f.type_grid_points), steps=int(f.type_steps),
                         sources=[f"{p} (human {hid})" for p, _, hid, _ in todo], progress=tick)
    rows = []
    for (p, df, hid, _), tf in zip(todo, fits):
        row = dict(file=str(p), human=str(hid), n_sequences=tf.n_sequences, n_steps=tf.n_steps,
                   loglik=tf.loglik, loglik_per_step=tf.loglik / max(tf.n_steps, 1))
        for j, t in enumerate(TRAITS):
            row[t] = float(tf.traits[j])
            row[f"std_{t}"] = float(tf.std[j])
            row[f"grid_std_{t}"] = float(tf.grid_std[j])
        if "type_id" in df.columns and isinstance(hid, (int, np.integer)) and int(hid) in truth:
            name, tr = truth[int(hid)]
            row["name"] = name
            for j, t in enumerate(TRAITS):
                row[f"true_{t}"] = float(tr[j])
        rows.append(row)
    if rows:
        pd.DataFrame(rows).to_parquet(ctx.out / "types.parquet")
    return len(rows)


def register(cfg=None) -> None:
    """Register the stage; with a config, its upstream follows ``fit.inputs`` (see ``upstream``)."""
    engine.register("fit", sections=SECTIONS, upstream=("abps_models",) if cfg is None else upstream(cfg))(compute)


register()  # default: the conservative upstream (correct for every config)


def _main():
    import hydra
    from omegaconf import DictConfig

    from pipelines import app

    @hydra.main(config_path="../conf", config_name="config", version_base="1.3")
    def run(cfg: DictConfig) -> None:
        with engine.user_errors("pipelines.fit"):  # bad config or input: its message and exit 2, no traceback
            app.check_at_start(cfg)
            app.enable_compilation_cache()  # a rerun skips the type fit's compiles
            app.load_stages()
            register(cfg)  # inputs given: no upstream stage needed
            keys = app.run_stages(cfg, ("fit",))
        from pipelines.summary import print_summary

        print_summary(app.run_dir(), list(keys))

    return run


main = _main()

if __name__ == "__main__":
    main()
