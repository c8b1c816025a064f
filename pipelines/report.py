"""Stage ``report``: every figure of the run as PNG and one self-contained ``report.html``.

Reads the upstream stages' parquet tables (``fabric_jax.analysis.load_run``), draws every
figure of ``fabric_jax.analysis.figures`` into ``<name>.png``, writes the tables behind
them (``regret_by_method.csv``, ``anova.csv``) and ``report.html``: the figures embedded
as base64 PNG and the tables as HTML, so the one file can be mailed or archived.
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
    "regret_curves": "ABPS performance: moving-average regret (oracle utility − utility, direct rollouts) and "
                     "utility over tasks per selection method; bands ±1 s.d. over seeds; dashed lines: type "
                     "switches; points: fraction of seeds whose policy changed at that task (right axis).",
    "long_term": "Long-term adaptation: success rate, human contribution, task efficiency and warnings over tasks "
                 "per selection method.",
    "library_heatmap": "Policy library: mean utility per task of every library policy with every known type "
                       "(the ABPS training grid); stars mark the best policy per type.",
    "library_pruning": "Library generation: mean utility of every candidate against random humans, which were "
                       "pruned, merged as near-duplicates or kept as cluster medoids.",
    "likelihood_matrix": "Human models: mean log-likelihood of each true type's simulated sequences under each "
                         "type's model; circles mark the most likely model per true type.",
    "behaviour": "Human types working alone: success, warnings, durations and the mix of human actions.",
    "short_term": "Short-term adaptation: proactive A-POMDP vs reactive vs the human alone, with a one-way ANOVA "
                  "per metric across the three controllers.",
    "fidelity": "Fidelity to the original (issue 14): per simulated type the distance of the 6-bit code histograms "
                "to the original's trained models on held-out cells, and the user study's controllers; the table "
                "lists every target, ours vs the original, met or not (fidelity stage).",
}

TABLE_TITLES = {"regret_by_method": "Regret by method", "anova": "One-way ANOVA across controllers (short term)",
                "fidelity": "Fidelity targets: ours vs the original"}


def _img_tag(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def write_report(run, out: Path, title: str = "fabric_jax run report", dpi: int = 110, progress=None,
                 fidelity_dir: Path | None = None) -> dict:
    """Figures (PNG), tables (CSV) and ``report.html`` of a ``RunTables`` into ``out``.

    ``progress``: an optional ``pipelines.progress.Progress`` advanced per step (drawing, each
    PNG, the tables and HTML). Returns {"figures": n, "files": [...]} (the figure and table file names).
    """
    from fabric_jax.analysis import figures as F

    from pipelines.progress import Progress

    bar = progress if progress is not None else Progress(1, "report", enabled=False)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bar.set_postfix_str("drawing figures")
    figs, tables = F.all_figures(run)
    if fidelity_dir is not None and (Path(fidelity_dir) / "fidelity.parquet").is_file():
        import pandas as pd

        fd = Path(fidelity_dir)
        opt = lambda f: pd.read_parquet(fd / f) if (fd / f).is_file() else None  # noqa: E731
        tables["fidelity"] = pd.read_parquet(fd / "fidelity.parquet")
        figs["fidelity"] = F.fidelity(tables["fidelity"], opt("per_type.parquet"), opt("short_term.parquet"))
    bar.set_total(len(figs) + 2)
    bar.update(1)
    sections, files = [], []
    for name, fig in figs.items():
        path = out / f"{name}.png"
        bar.set_postfix_str(path.name)
        fig.savefig(path, dpi=dpi)
        bar.update(1)
        png = path.read_bytes()
        files.append(path.name)
        sections.append(f'<section id="{name}"><h2>{html.escape(name.replace("_", " "))}</h2>'
                        f'<figure>{_img_tag(png, name)}<figcaption>{html.escape(CAPTIONS.get(name, ""))}'
                        f'</figcaption></figure></section>')
    tab_html = []
    for name, df in tables.items():
        df.to_csv(out / f"{name}.csv", index=False)
        files.append(f"{name}.csv")
        tab_html.append(f'<section id="table-{name}"><h2>{html.escape(TABLE_TITLES.get(name, name))}</h2>'
                        + df.to_html(index=False, float_format=lambda v: f"{v:.4g}", na_rep="n/a",
                                     classes="table", border=0)
                        + "</section>")
    toc = "".join(f'<li><a href="#{n}">{html.escape(n.replace("_", " "))}</a></li>' for n in figs)
    toc += "".join(f'<li><a href="#table-{n}">{html.escape(TABLE_TITLES.get(n, n))}</a></li>' for n in tables)
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ font-family: sans-serif; max-width: 1300px; margin: 2em auto; padding: 0 1em; color: #222; }}
img {{ max-width: 100%; height: auto; border: 1px solid #ddd; }}
figcaption {{ color: #555; font-size: 0.9em; margin-top: 0.3em; }}
table.table {{ border-collapse: collapse; font-size: 0.85em; }}
table.table th, table.table td {{ border-bottom: 1px solid #ddd; padding: 0.2em 0.6em; text-align: right; }}
</style></head><body>
<h1>{html.escape(title)}</h1>
<p>Run directory: <code>{html.escape(str(run.run_dir))}</code>; written {html.escape(time.strftime("%Y-%m-%d %H:%M:%S"))}.
All numbers are read from the run's parquet tables.</p>
<ul>{toc}</ul>
{"".join(sections)}
{"".join(tab_html)}
</body></html>
"""
    (out / "report.html").write_text(doc, encoding="utf-8")
    files.append("report.html")
    bar.set_postfix_str("report.html")
    bar.update(1)
    return {"figures": len(figs), "files": files}


@engine.register("report", sections=("seed",), upstream=UPSTREAM)
def compute(ctx: engine.StageContext) -> dict:
    from fabric_jax.analysis import load_run

    run = load_run(ctx.run_dir, stage_dirs={s: ctx.inputs[s] for s in UPSTREAM})
    with common.progress(ctx, 2, "report: figures and HTML") as bar:
        res = write_report(run, ctx.out, title=f"fabric_jax run report: {ctx.cfg.get('run_name', ctx.run_dir.name)}",
                           progress=bar, fidelity_dir=ctx.inputs["fidelity"])
    log.info("report: %d figures, %s", res["figures"], ctx.run_dir / "report" / "report.html")
    return {"figures": res["figures"], "html": "report.html"}


main = entry(("report",))

if __name__ == "__main__":
    main()
