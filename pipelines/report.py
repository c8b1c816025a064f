"""Stage ``report``: every figure of the run as PNG and one self-contained ``report.html``.

Reads the upstream stages' parquet tables (``fabric_jax.analysis.load_run``), draws every
figure of ``fabric_jax.analysis.figures`` into ``<name>.png``, writes the tables behind
them (``regret_by_method.csv``, ``short_term_tests.csv``, ``headline.csv``) and ``report.html``:
a run summary (package version, git commit, config, headline numbers), a sanity panel, the
figures embedded as base64 PNG with a caption and a sentence of interpretation each, and the
tables as HTML, so the one file can be mailed or archived.
"""

from __future__ import annotations

import base64
import html
import logging
import time
from pathlib import Path

from pipelines import common, engine
from pipelines.app import entry

log = logging.getLogger("fabric_jax.pipeline")

UPSTREAM = ("humans", "library", "abps_models", "evaluate", "fidelity")

CAPTIONS = {
    "regret_curves": "ABPS performance of the proposed method (EI) and the baselines: moving-average regret and "
                     "utility over tasks. Regret = the realised utility of the best library policy for the human "
                     "of the task (every library policy run on the same seeds and tasks, common random numbers; "
                     "the oracle keeps the policy with the best realised mean over the human's segment) minus the "
                     "utility obtained, so the oracle's regret is 0 and a policy kept for a whole segment never has "
                     "negative regret there. Bands: 95% t-intervals over seeds. Dashed lines: type switches. "
                     "Methods with identical picks are drawn slightly offset and named in a yellow box. The model "
                     "regret (the performance model's expected regret) is a separate column of the table.",
    "regret_heuristics": "The other selection heuristics (PI, greedy, UCB, Thompson), EI for reference; same "
                         "regret definition and 95% intervals as above.",
    "long_term": "Long-term adaptation: success rate, human contribution, task efficiency and warnings over tasks "
                 "for EI and the baselines; 95% intervals over seeds clipped to each metric's range (rates in "
                 "[0, 1], warnings >= 0).",
    "type_belief": "ABPS's belief over the model's human types after each task (one session of EI; red rings: the "
                   "true type, crosses: the most likely type, dashed: type switches) and the belief on the true "
                   "type for every seed.",
    "why_policy": "Why this policy: every library policy's score under EI at each task (scaled per task, 1 = the "
                  "best), EI's pick (circle) and the oracle's pick (cross, the realised best).",
    "state_belief": "The robot's belief over the A-POMDP's states step by step within one task of the ABPS training "
                    "grid (red rings: the true state; the robot's action above each step).",
    "library_heatmap": "Policy library: mean utility per task of every library policy with every known type "
                       "(the ABPS training grid); stars mark the best policy per type.",
    "library_pruning": "Library generation: mean utility of every candidate against random humans, which were "
                       "pruned, merged as near-duplicates or kept as cluster medoids (cN: cluster N; the same "
                       "outcome colours in both panels).",
    "likelihood_matrix": "Human models: mean log-likelihood of each true type's simulated sequences under each "
                         "type's model; circles mark the most likely model per true type.",
    "behaviour": "Human types working alone: success rates, warnings per task, task durations and the mix of "
                 "human actions, one row per type.",
    "short_term": "Short-term adaptation: proactive A-POMDP vs reactive vs the human alone on the same (type, seed) "
                  "units (mean over tasks; grey lines join a unit's three values). Friedman test across the three "
                  "controllers with Kendall's W; Wilcoxon signed-rank test of proactive vs reactive with the "
                  "matched-pairs rank-biserial r. Thick black lines: medians; diamonds: means.",
    "fidelity": "Fidelity to the original (issue 14): per simulated type the distance of the 6-bit code histograms "
                "to the original's trained models on held-out cells, and the user study's controllers; the table "
                "lists every target, ours vs the original, met or not (fidelity stage).",
}

TABLE_TITLES = {"regret_by_method": "Regret by method (95% CI over seeds)",
                "short_term_tests": "Short term: Friedman and Wilcoxon signed-rank tests on (type, seed) units",
                "fidelity": "Fidelity targets: ours vs the original"}


def _img_tag(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def git_commit(path: Path | None = None) -> str | None:
    """The git commit (12 hex digits, "+dirty" with uncommitted changes) of the checkout holding ``path``
    (default: this package's), or None outside a git checkout or without git."""
    import subprocess

    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=where, capture_output=True, text=True,
                              timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=where,
                               capture_output=True, text=True, timeout=10)
        return head.stdout.strip() + ("+dirty" if dirty.returncode == 0 and dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def _export_excluded(run_dir: Path) -> list | None:
    import json

    f = Path(run_dir) / "export" / "stage.json"
    if not f.is_file():
        return None
    try:
        return list(json.loads(f.read_text()).get("summary", {}).get("excluded", []))
    except ValueError:
        return None


def _config_text(config) -> str:
    import yaml

    if config is None:
        return "(no config given)"
    try:
        from omegaconf import OmegaConf

        if OmegaConf.is_config(config):
            config = OmegaConf.to_container(config, resolve=False)
    except ImportError:
        pass
    return yaml.safe_dump(config, sort_keys=False, default_flow_style=False)


def save_png(fig, path, dpi: int = 100) -> None:
    """``fig.savefig(path, dpi=dpi)`` with the layout engine run once: ``savefig`` draws a figure with a layout
    engine twice (a draw with rendering off to place the layout, then the rendering draw); here the constrained
    layout is placed at ``dpi`` first and the figure saved without any engine: the same bytes, one draw less.
    (``set_layout_engine("none")`` leaves a placeholder engine, for which ``savefig`` still makes the extra draw:
    the engine is removed instead, with the rc keys that would make ``None`` mean a layout held off.)"""
    import matplotlib

    engine = fig.get_layout_engine()
    if engine is not None:
        fig.set_dpi(dpi)
        engine.execute(fig)
        with matplotlib.rc_context({"figure.autolayout": False, "figure.constrained_layout.use": False}):
            fig.set_layout_engine(None)
    fig.savefig(path, dpi=dpi)


def _table_html(df, cls: str = "table") -> str:
    return df.to_html(index=False, float_format=lambda v: f"{v:.4g}", na_rep="n/a", classes=cls, border=0)


def write_report(run, out: Path, title: str = "fabric_jax run report", dpi: int = 100, progress=None,
                 fidelity_dir: Path | None = None, config=None, mjx_video: Path | None = None) -> dict:
    """Figures (PNG), tables (CSV) and ``report.html`` of a ``RunTables`` into ``out``.

    The HTML opens with a run summary (package version, git commit, config, the headline numbers) and
    a sanity panel (``fabric_jax.analysis.summary.sanity_checks``), then one section per figure with its
    caption and a sentence of interpretation, then the tables. ``config``: the run's config (mapping or
    OmegaConf); ``mjx_video``: an optional GIF of an MJX rollout embedded in its own section.
    ``progress``: an optional ``pipelines.progress.Progress`` advanced per step (drawing, each
    PNG, the tables and HTML). Returns {"figures": n, "files": [...], "checks": [Check, ...]}.
    """
    import fabric_jax
    from fabric_jax.analysis import figures as F
    from fabric_jax.analysis import summary as S

    from pipelines.progress import Progress

    bar = progress if progress is not None else Progress(1, "report", enabled=False)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bar.set_postfix_str("drawing figures")
    figs, tables = F.all_figures(run)
    if fidelity_dir is not None and (Path(fidelity_dir) / "fidelity.parquet").is_file():
        import matplotlib
        import pandas as pd

        fd = Path(fidelity_dir)
        opt = lambda f: pd.read_parquet(fd / f) if (fd / f).is_file() else None  # noqa: E731
        tables["fidelity"] = pd.read_parquet(fd / "fidelity.parquet")
        with matplotlib.rc_context(F.FONT):
            figs["fidelity"] = F.fidelity(tables["fidelity"], opt("per_type.parquet"), opt("short_term.parquet"))
    bar.set_total(len(figs) + 2)
    bar.update(1)
    checks = S.sanity_checks(run.evaluation, _export_excluded(run.run_dir), tables.get("fidelity"))
    notes = S.interpretations(list(figs), tables, run)
    sections, files = [], []
    for name, fig in figs.items():
        path = out / f"{name}.png"
        bar.set_postfix_str(path.name)
        save_png(fig, path, dpi=dpi)
        bar.update(1)
        png = path.read_bytes()
        files.append(path.name)
        sections.append(f'<section id="{name}"><h2>{html.escape(name.replace("_", " "))}</h2>'
                        f'<p class="note">{html.escape(notes.get(name, ""))}</p>'
                        f'<figure>{_img_tag(png, name)}<figcaption>{html.escape(CAPTIONS.get(name, ""))}'
                        f'</figcaption></figure></section>')
    if mjx_video is not None and Path(mjx_video).is_file():
        data = base64.b64encode(Path(mjx_video).read_bytes()).decode()
        sections.append('<section id="mjx_rollout"><h2>MJX rollout</h2><p class="note">A short rollout of the '
                        'MJX physics backend, rendered headless with MuJoCo\'s renderer.</p><figure>'
                        f'<img alt="mjx_rollout" src="data:image/gif;base64,{data}"><figcaption>MJX rollout '
                        '(GIF)</figcaption></figure></section>')
    tab_html = []
    for name, df in tables.items():
        df.to_csv(out / f"{name}.csv", index=False)
        files.append(f"{name}.csv")
        tab_html.append(f'<section id="table-{name}"><h2>{html.escape(TABLE_TITLES.get(name, name))}</h2>'
                        + _table_html(df) + "</section>")
    head = S.headline_table(run.evaluation)
    head.to_csv(out / "headline.csv", index=False)
    files.append("headline.csv")
    commit = git_commit() or "not available (not a git checkout)"
    meta = [("package", f"fabric_jax {fabric_jax.__version__}"), ("git commit", commit),
            ("run directory", str(run.run_dir)), ("written", time.strftime("%Y-%m-%d %H:%M:%S %Z"))]
    meta_html = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in meta)
    n_bad = sum(not c.ok for c in checks)
    check_html = "".join(
        f'<li class="{"ok" if c.ok else "warn"}"><b>{"OK" if c.ok else "CHECK"}</b> {html.escape(c.name)}: '
        f'{html.escape(c.detail)}</li>' for c in checks)
    summary_html = (
        '<section id="summary"><h2>Run summary</h2>'
        f'<table class="meta">{meta_html}</table>'
        '<h3>Headline numbers (per task, 95% CI over seeds)</h3>' + _table_html(head)
        + f'<details><summary>Configuration</summary><pre>{html.escape(_config_text(config))}</pre></details>'
        '</section>'
        f'<section id="sanity"><h2>Sanity checks ({n_bad} to look at)</h2><ul class="checks">{check_html}</ul>'
        '</section>')
    toc_items = [("summary", "run summary"), ("sanity", "sanity checks")]
    toc_items += [(n, n.replace("_", " ")) for n in figs]
    if mjx_video is not None and Path(mjx_video).is_file():
        toc_items.append(("mjx_rollout", "MJX rollout"))
    toc_items += [(f"table-{n}", TABLE_TITLES.get(n, n)) for n in tables]
    toc = "".join(f'<li><a href="#{a}">{html.escape(t)}</a></li>' for a, t in toc_items)
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ font-family: sans-serif; font-size: 16px; max-width: 1400px; margin: 2em auto; padding: 0 1em; color: #222; }}
img {{ max-width: 100%; height: auto; border: 1px solid #ddd; }}
figcaption {{ color: #444; font-size: 0.95em; margin-top: 0.3em; }}
p.note {{ font-size: 1.05em; background: #f3f7fb; border-left: 4px solid #4a7ab5; padding: 0.4em 0.8em; }}
table.table, table.meta {{ border-collapse: collapse; font-size: 0.9em; }}
table.table th, table.table td, table.meta th, table.meta td {{ border-bottom: 1px solid #ddd; padding: 0.2em 0.6em;
  text-align: right; }}
table.meta th {{ text-align: left; }}
ul.checks li.ok {{ color: #1b5e20; }}
ul.checks li.warn {{ color: #b71c1c; }}
pre {{ font-size: 0.85em; background: #f6f6f6; padding: 0.6em; overflow-x: auto; }}
</style></head><body>
<h1>{html.escape(title)}</h1>
<p>All numbers are read from the run's parquet tables.</p>
<ul>{toc}</ul>
{summary_html}
{"".join(sections)}
{"".join(tab_html)}
</body></html>
"""
    (out / "report.html").write_text(doc, encoding="utf-8")
    files.append("report.html")
    bar.set_postfix_str("report.html")
    bar.update(1)
    return {"figures": len(figs), "files": files, "checks": checks}


@engine.register("report", sections=("seed",), upstream=UPSTREAM)
def compute(ctx: engine.StageContext) -> dict:
    from fabric_jax.analysis import load_run

    run = load_run(ctx.run_dir, stage_dirs={s: ctx.inputs[s] for s in UPSTREAM})
    video = None
    rec = ctx.inputs["abps_models"] / "rollouts.mcap"
    if str(ctx.cfg.get("sim", {}).get("backend", "")) == "mjx" and rec.is_file():
        from fabric_jax.analysis.video import rollout_gif

        video = rollout_gif(rec, ctx.out / "mjx_rollout.gif")  # None (with a log line) without headless GL
    with common.progress(ctx, 2, "report: figures and HTML") as bar:
        res = write_report(run, ctx.out, title=f"fabric_jax run report: {ctx.cfg.get('run_name', ctx.run_dir.name)}",
                           progress=bar, fidelity_dir=ctx.inputs["fidelity"], config=ctx.cfg, mjx_video=video)
    bad = [c for c in res["checks"] if not c.ok]
    for c in bad:
        log.warning("report: sanity check %r: %s", c.name, c.detail)
    log.info("report: %d figures, %d sanity checks to look at, %s", res["figures"], len(bad),
             ctx.run_dir / "report" / "report.html")
    return {"figures": res["figures"], "html": "report.html", "sanity_flags": [c.name for c in bad]}


main = entry(("report",))

if __name__ == "__main__":
    main()
