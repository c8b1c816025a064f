"""Report stage and figures, against the tables of a real tiny pipeline run."""

from __future__ import annotations

import base64
import re
import shutil
import struct

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from fabric_jax.analysis import RunDirError, figures as F, load_run, load_table
from tests.fixtures_tiny_run import tiny_run  # noqa: F401  (shared session fixture)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == PNG_MAGIC, "not a PNG file"
    w, h = struct.unpack(">II", data[16:24])  # IHDR width, height
    return w, h


@pytest.fixture(scope="module")
def run(tiny_run):  # noqa: F811
    return load_run(tiny_run)


@pytest.fixture(scope="module")
def report_dir(tiny_run):  # noqa: F811
    return tiny_run / "report"


def test_report_stage_writes_every_figure_as_a_non_empty_png(report_dir):
    for name in F.FIGURES:
        path = report_dir / f"{name}.png"
        assert path.is_file(), f"report stage did not write {path.name}"
        w, h = png_size(path.read_bytes())
        assert w >= 300 and h >= 200, f"{path.name} is only {w}x{h} pixels"
        assert path.stat().st_size > 5000, f"{path.name} is suspiciously small ({path.stat().st_size} bytes)"


def test_report_html_embeds_every_figure_and_the_tables(report_dir):
    doc = (report_dir / "report.html").read_text(encoding="utf-8")
    embedded = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,([A-Za-z0-9+/=]+)"', doc)
    by_name = dict(embedded)
    assert set(by_name) == set(F.FIGURES) | {"fidelity"}  # the fidelity stage's figure (pipelines.report)
    for name, b64 in by_name.items():
        assert base64.b64decode(b64) == (report_dir / f"{name}.png").read_bytes(), f"{name}: HTML image != PNG file"
    assert "src=\"http" not in doc and "<script" not in doc, "report.html must be self-contained"
    assert "One-way ANOVA" in doc and "Regret by method" in doc and "Fidelity targets" in doc
    for metric, _ in F.SHORT_TERM_METRICS:
        assert f"<td>{metric}</td>" in doc, f"ANOVA row for {metric} missing from the HTML"


def test_report_anova_is_scipy_f_oneway_on_the_parquet_table(tiny_run, report_dir):  # noqa: F811
    st = pd.read_parquet(tiny_run / "evaluate" / "short_term.parquet")
    written = pd.read_csv(report_dir / "anova.csv").set_index("metric")
    for metric, _ in F.SHORT_TERM_METRICS:
        unit = st.assign(v=st[metric].astype(float)).groupby(["controller", "type_id", "seed"]).v.mean()
        groups = [unit.xs(c, level="controller").to_numpy() for c in F.CONTROLLERS]
        if np.ptp(np.concatenate(groups)) == 0:
            assert np.isnan(written.loc[metric, "F"]) and "identical" in written.loc[metric, "note"]
            continue
        res = stats.f_oneway(*groups)
        np.testing.assert_allclose(written.loc[metric, "F"], res.statistic, rtol=1e-6, err_msg=metric)
        np.testing.assert_allclose(written.loc[metric, "p_value"], res.pvalue, rtol=1e-6, atol=1e-300)
        for c, g in zip(F.CONTROLLERS, groups):
            assert written.loc[metric, f"n_{c}"] == len(g)


def test_regret_summary_matches_the_evaluation_table(run, report_dir):
    ev = run.evaluation
    written = pd.read_csv(report_dir / "regret_by_method.csv")
    assert set(zip(written.scenario, written.method)) == set(zip(ev.scenario, ev.method))
    for _, row in written.iterrows():
        d = ev[(ev.scenario == row.scenario) & (ev.method == row.method)]
        np.testing.assert_allclose(row.mean_regret, d.groupby("seed").regret.mean().mean(), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(row.cumulative_regret, d.groupby("seed").regret.sum().mean(), rtol=1e-9,
                                   atol=1e-9)
        np.testing.assert_allclose(row.policy_change_rate, d.policy_changed.mean(), rtol=1e-9)


def test_regret_curve_lines_are_the_moving_average_of_the_table(run):
    ev = run.evaluation
    w = 2
    fig = F.regret_curves(ev, window=w)
    scenarios = F._ordered(ev.scenario, F.SCENARIO_ORDER)
    ax = fig.axes[0]  # first metric (regret) of the first scenario
    lines = {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}
    d0 = ev[ev.scenario == scenarios[0]]
    for method in d0.method.unique():
        d = d0[d0.method == method].sort_values(["seed", "task"])
        ma = d.groupby("seed").regret.transform(lambda s: s.rolling(w, min_periods=1).mean())
        expected = ma.groupby(d.task).mean()
        x, y = lines[method].get_data()
        np.testing.assert_allclose(x, expected.index.to_numpy())
        np.testing.assert_allclose(y, expected.to_numpy(), rtol=1e-6, atol=1e-9, err_msg=method)
    switches = sorted(t for t in d0.loc[d0.switch, "task"].unique() if t > d0.task.min())
    vlines = sorted(ln.get_xdata()[0] + 0.5 for ln in ax.get_lines() if ln.get_linestyle() == "--")
    assert vlines == switches, "type switches must be marked where the table says switch"


def test_figures_label_their_axes_and_have_legends(run):
    figs, tables = F.all_figures(run)
    assert set(figs) == set(F.FIGURES) and set(tables) == {"regret_by_method", "anova"}
    for name, fig in figs.items():
        visible = [a for a in fig.axes if a.get_visible() and a.get_label() != "<colorbar>"]
        assert visible, name
        for ax in visible:
            if ax.has_data():
                assert ax.get_ylabel(), f"{name}: an axis without a y label"
        assert fig.legends or any(a.get_legend() is not None for a in fig.axes), f"{name}: no legend"
        assert any(a.get_xlabel() for a in visible), f"{name}: no x label"


def test_heatmap_cells_are_the_mean_utility_per_pair(run):
    fig = F.library_heatmap(run.tasks)
    img = fig.axes[0].get_images()[0].get_array()
    expected = run.tasks.groupby(["policy_id", "type_id"]).utility.mean().unstack().sort_index().to_numpy()
    np.testing.assert_allclose(np.asarray(img), expected, rtol=1e-6)


def test_missing_table_is_named_with_its_stage(tiny_run, tmp_path):  # noqa: F811
    broken = tmp_path / "run"
    shutil.copytree(tiny_run, broken, ignore=shutil.ignore_patterns("*.png", "*.html", "export"))
    (broken / "evaluate" / "short_term.parquet").unlink()
    with pytest.raises(RunDirError, match=r"short_term\.parquet.*evaluate"):
        load_run(broken)
    with pytest.raises(RunDirError, match="does not exist"):
        load_run(tmp_path / "no_such_run")
    # a table lacking a column the analyses read
    lib = pd.read_parquet(broken / "library" / "report.parquet").drop(columns=["medoid"])
    lib.to_parquet(broken / "library" / "report.parquet")
    with pytest.raises(RunDirError, match=r"report\.parquet: missing columns \['medoid'\]"):
        load_table(broken, "library_report")


def test_anova_of_constant_metric_is_flagged_not_silent_nan(run):
    st = run.short_term.assign(warnings=run.short_term.warnings * 0)
    table = F.anova_table(st, ["warnings", "utility"])
    row = table.set_index("metric").loc["warnings"]
    assert np.isnan(row.F) and "identical" in row.note
    assert np.isfinite(table.set_index("metric").loc["utility", "F"])
