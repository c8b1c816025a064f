"""Collect a Hydra multirun (``-m`` sweep) into one table.

Every job directory of the sweep (``multirun/<run_name>/<n>/``) contributes one row: its
overrides (one column per swept key), the scalar summaries of its stages
(``<stage>/<field>``), and, when the evaluate stage ran, the mean regret per selection
method (``regret/<method>``). Override values are typed as YAML reads them (``seed=3`` is an
integer); multi-line summary text (printed tables) is left out. Written as ``sweep.parquet`` and
``sweep.csv`` in the sweep directory, with the paired statistics across configs
(``sweep_stats.parquet``: seeds and types are paired, confidence intervals, Wilcoxon / paired t)
and a paper-ready table (``sweep_table.md``, ``sweep_table.tex``), automatically at the end of a multirun (``CollectSweep`` callback in
``conf/config.yaml``) or by hand: ``python -m pipelines.collect SWEEP_DIR``.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from hydra.experimental.callback import Callback

log = logging.getLogger("fabric_jax.pipeline")


def _value(v: str):
    """An override's value as YAML reads it (``seed=3`` -> 3, ``x=0.5`` -> 0.5, ``f=true`` -> True); lists,
    mappings and anything YAML cannot read stay the override's text."""
    import yaml

    try:
        val = yaml.safe_load(v)
    except yaml.YAMLError:
        return v
    return val if isinstance(val, (bool, int, float, str)) else v


def _overrides(job: Path) -> dict:
    import yaml

    f = job / ".hydra" / "overrides.yaml"
    out = {}
    for item in yaml.safe_load(f.read_text()) or []:
        k, _, v = str(item).partition("=")
        out[k.lstrip("+~")] = _value(v)
    return out


def job_row(job: Path) -> dict:
    """One sweep job's overrides (typed as YAML reads them), scalar stage summaries (multi-line text, such
    as printed tables, left out) and regret by method."""
    row = {"job": job.name, **_overrides(job)}
    for rec in sorted(job.glob("*/stage.json")):
        stage = rec.parent.name
        try:
            summary = json.loads(rec.read_text()).get("summary", {})
        except ValueError:
            continue
        for k, v in summary.items():
            if isinstance(v, str) and "\n" in v:
                continue  # a printed table is not a column
            if isinstance(v, (int, float, str, bool)) or v is None:
                row[f"{stage}/{k}"] = v
    ev = job / "evaluate" / "evaluation.parquet"
    if ev.exists():
        df = pd.read_parquet(ev, columns=["method", "regret"])
        for m, r in df.groupby("method").regret.mean().items():
            row[f"regret/{m}"] = float(r)
    return row


def _jobs(sweep_dir: Path) -> list[Path]:
    jobs = [d for d in sweep_dir.iterdir() if d.is_dir() and (d / ".hydra" / "overrides.yaml").exists()]
    if not jobs:
        raise FileNotFoundError(f"{sweep_dir}: no sweep jobs (no <n>/.hydra/overrides.yaml)")
    jobs.sort(key=lambda d: (not d.name.isdigit(), int(d.name) if d.name.isdigit() else 0, d.name))
    return jobs


def _label(job: Path) -> str:
    o = _overrides(job)
    return ", ".join(f"{k}={v}" for k, v in o.items()) or job.name


def paired_stats(sweep_dir: str | Path, metric: str = "regret", method: str = "ei", reference: str | None = None,
                 level: float = 0.95) -> pd.DataFrame:
    """Paired comparison of the sweep's configs on ``metric`` of ``method`` (evaluate/evaluation.parquet).

    The unit is (scenario, seed): the mean of ``metric`` over the session's tasks. Jobs of one sweep
    share the seeds and the type orders (the same ``seed`` config), so every unit is paired across
    configs. One row per (config, scenario): mean and its ``level`` t-interval, the difference to the
    ``reference`` job (default: the first) with its interval, the Wilcoxon signed-rank p-value and the
    paired t-test p-value (scipy; 1.0 where every difference is 0), and the number of pairs.
    """
    from scipy import stats

    sweep_dir = Path(sweep_dir)
    units = {}
    for job in _jobs(sweep_dir):
        f = job / "evaluate" / "evaluation.parquet"
        if not f.exists():
            continue
        import pyarrow.parquet as pq

        cols = ["scenario", "method", "seed", metric]
        lacking = [c for c in cols if c not in pq.read_schema(f).names]
        if lacking:
            raise ValueError(f"{f}: lacks columns {lacking} (the paired statistics need {cols})")
        df = pd.read_parquet(f, columns=cols)
        if method not in set(df.method):
            raise ValueError(f"{f}: no rows for method {method!r} (methods: {sorted(set(df.method))})")
        units[job.name] = (_label(job), df[df.method == method].groupby(["scenario", "seed"])[metric].mean())
    if not units:
        raise FileNotFoundError(f"{sweep_dir}: no job has evaluate/evaluation.parquet")
    seeds = {str(_overrides(j).get("seed", "")) for j in _jobs(sweep_dir) if j.name in units}
    if len(seeds) > 1:
        log.warning("collect: the sweep varies 'seed' (%s): the jobs' humans and keys differ, so the (scenario, "
                    "seed) units are not truly paired across configs", ", ".join(sorted(seeds)))
    ref = next(iter(units)) if reference is None else str(reference)
    if ref not in units:
        raise ValueError(f"paired_stats: reference job {ref!r} not in the sweep (jobs: {list(units)})")
    ref_u = units[ref][1]

    def ci(x):
        x = np.asarray(x, float)
        m = float(x.mean())
        if x.size < 2:
            return m, m, m
        h = float(stats.t.ppf(0.5 + level / 2, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size))
        return m, m - h, m + h

    rows = []
    for job, (label, u) in units.items():
        for sc in u.index.get_level_values("scenario").unique():
            a = u.xs(sc, level="scenario")
            b = ref_u.xs(sc, level="scenario") if sc in ref_u.index.get_level_values("scenario") else a.iloc[:0]
            common = a.index.intersection(b.index)
            m, lo, hi = ci(a.to_numpy())
            row = dict(job=job, config=label, scenario=sc, method=method, metric=metric, mean=m, ci_low=lo,
                       ci_high=hi, n_seeds=len(a), reference=ref, n_pairs=len(common))
            d = (a.loc[common] - b.loc[common]).to_numpy(float)
            if len(d):
                dm, dlo, dhi = ci(d)
                row.update(diff=dm, diff_ci_low=dlo, diff_ci_high=dhi)
                if len(d) < 2 or np.allclose(d, 0):
                    row.update(wilcoxon_p=1.0 if np.allclose(d, 0) else np.nan,
                               ttest_p=1.0 if np.allclose(d, 0) else np.nan)
                else:
                    row["wilcoxon_p"] = float(stats.wilcoxon(d, zero_method="wilcox").pvalue) if np.any(d != 0) else 1.0
                    row["ttest_p"] = float(stats.ttest_1samp(d, 0.0).pvalue) if d.std() > 0 else 0.0
            rows.append(row)
    return pd.DataFrame(rows)


def _num(v, digits: int = 3) -> str:
    if isinstance(v, (float, np.floating)):
        return "n/a" if not np.isfinite(v) else f"{v:.{digits}g}"
    return str(v)


def paper_table(stats_table: pd.DataFrame) -> pd.DataFrame:
    """The paired statistics as a paper's table: config, scenario, mean [95% CI], difference [CI], p."""
    t = stats_table
    return pd.DataFrame({
        "config": t.config, "scenario": t.scenario,
        f"{t.metric.iloc[0]} ({t.method.iloc[0]})": [f"{_num(m)} [{_num(lo)}, {_num(hi)}]"
                                                    for m, lo, hi in zip(t["mean"], t.ci_low, t.ci_high)],
        "diff. vs ref.": [("ref." if j == r else f"{_num(m)} [{_num(lo)}, {_num(hi)}]")
                          for j, r, m, lo, hi in zip(t.job, t.reference, t.get("diff", np.nan),
                                                     t.get("diff_ci_low", np.nan), t.get("diff_ci_high", np.nan))],
        "Wilcoxon p": [("" if j == r else _num(p)) for j, r, p in zip(t.job, t.reference, t.get("wilcoxon_p", np.nan))],
        "pairs": t.n_pairs,
    })


def to_markdown(df: pd.DataFrame) -> str:
    """A GitHub-flavoured Markdown table (``|`` in cells escaped)."""
    cell = lambda v: _num(v).replace("|", "\\|")  # noqa: E731
    lines = ["| " + " | ".join(cell(c) for c in df.columns) + " |", "|" + "|".join("---" for _ in df.columns) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines) + "\n"


def to_latex(df: pd.DataFrame, caption: str = "", label: str = "tab:sweep") -> str:
    """A booktabs LaTeX table (special characters escaped; needs ``\\usepackage{booktabs}``)."""
    esc = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}",
           "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "\\": r"\textbackslash{}"}
    cell = lambda v: "".join(esc.get(ch, ch) for ch in _num(v))  # noqa: E731
    out = [r"\begin{table}[t]", r"\centering", r"\begin{tabular}{" + "l" * 2 + "r" * (len(df.columns) - 2) + "}",
           r"\toprule", " & ".join(cell(c) for c in df.columns) + r" \\", r"\midrule"]
    out += [" & ".join(cell(v) for v in row) + r" \\" for row in df.itertuples(index=False)]
    out += [r"\bottomrule", r"\end{tabular}"]
    if caption:
        out.append(r"\caption{" + cell(caption) + "}")
    out += [r"\label{" + label + "}", r"\end{table}"]
    return "\n".join(out) + "\n"


def collect(sweep_dir: str | Path) -> pd.DataFrame:
    """The sweep table of ``sweep_dir`` (jobs ordered by number); also written beside it, with, when the
    jobs ran the evaluation, the paired statistics of EI's regret across configs (``sweep_stats.parquet``)
    and that table ready for a paper (``sweep_table.md``, ``sweep_table.tex``)."""
    sweep_dir = Path(sweep_dir)
    jobs = _jobs(sweep_dir)
    table = pd.DataFrame([job_row(j) for j in jobs])
    table.to_parquet(sweep_dir / "sweep.parquet")
    table.to_csv(sweep_dir / "sweep.csv", index=False)
    if any((j / "evaluate" / "evaluation.parquet").exists() for j in jobs):
        try:
            st = paired_stats(sweep_dir)
        except ValueError as e:
            log.warning("collect: no paired statistics: %s", e)
        else:
            st.to_parquet(sweep_dir / "sweep_stats.parquet")
            paper = paper_table(st)
            (sweep_dir / "sweep_table.md").write_text(to_markdown(paper), encoding="utf-8")
            (sweep_dir / "sweep_table.tex").write_text(
                to_latex(paper, caption="Mean regret per task of EI per config (95% CI over seeds) and its paired "
                                        "difference to the reference config (same seeds and types)."),
                encoding="utf-8")
    return table


class CollectSweep(Callback):
    """Hydra callback: collect the sweep table when a multirun ends."""

    def on_multirun_end(self, config, **kwargs) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        try:
            table = collect(sweep_dir)
        except FileNotFoundError as e:
            log.warning("collect: %s", e)
            return
        print(f"\nsweep of {len(table)} jobs -> {sweep_dir / 'sweep.parquet'}")
        print(table.to_string(index=False, max_colwidth=30))


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m pipelines.collect SWEEP_DIR", file=sys.stderr)
        return 2
    print(collect(args[0]).to_string(index=False, max_colwidth=30))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
