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
    assert "Friedman and Wilcoxon" in doc and "Regret by method" in doc and "Fidelity targets" in doc
    for metric, _ in F.SHORT_TERM_METRICS:
        assert f"<td>{metric}</td>" in doc, f"test row for {metric} missing from the HTML"
    # run summary and sanity panel
    import fabric_jax

    assert 'id="summary"' in doc and f"fabric_jax {fabric_jax.__version__}" in doc and "git commit" in doc
    assert 'id="sanity"' in doc and "mean regret &gt;= 0" in doc
    assert "best library policy for the human" in doc, "the regret caption must define regret"
    # the export drops 'reactive', which the tiny run's evaluation picks: the panel must say so
    ev = pd.read_parquet(report_dir.parent / "evaluate" / "evaluation.parquet")
    if "reactive" in set(ev[ev.method != "oracle"].policy):
        import html

        assert re.search(r"<b>CHECK</b> what was evaluated is exported: the export drops \['reactive'\]",
                         html.unescape(doc))


def test_report_friedman_and_wilcoxon_are_scipy_on_the_parquet_units(tiny_run, report_dir):  # noqa: F811
    st = pd.read_parquet(tiny_run / "evaluate" / "short_term.parquet")
    written = pd.read_csv(report_dir / "short_term_tests.csv").set_index("metric")
    for metric, _ in F.SHORT_TERM_METRICS:
        unit = st.assign(v=st[metric].astype(float)).groupby(["controller", "type_id", "seed"]).v.mean()
        wide = unit.unstack("controller")[list(F.CONTROLLERS)]
        assert written.loc[metric, "n_units"] == len(wide) == st.groupby(["type_id", "seed"]).ngroups
        for c in F.CONTROLLERS:
            np.testing.assert_allclose(written.loc[metric, f"median_{c}"], wide[c].median(), rtol=1e-9)
        if (wide.nunique(axis=1) == 1).all():
            assert written.loc[metric, "friedman_p"] == 1.0
            continue
        res = stats.friedmanchisquare(*(wide[c].to_numpy() for c in F.CONTROLLERS))
        np.testing.assert_allclose(written.loc[metric, "friedman_chi2"], res.statistic, rtol=1e-6, err_msg=metric)
        np.testing.assert_allclose(written.loc[metric, "friedman_p"], res.pvalue, rtol=1e-6, atol=1e-300)
        np.testing.assert_allclose(written.loc[metric, "kendall_w"], res.statistic / (len(wide) * 2), rtol=1e-6)
        d = wide.proactive - wide.reactive
        if (d != 0).any():
            w = stats.wilcoxon(wide.proactive, wide.reactive, zero_method="wilcox")
            np.testing.assert_allclose(written.loc[metric, "p_proactive_vs_reactive"], w.pvalue, rtol=1e-6)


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
        per_seed = d.groupby("seed").regret.mean().to_numpy()
        if len(per_seed) > 1:
            h = stats.t.ppf(0.975, len(per_seed) - 1) * per_seed.std(ddof=1) / np.sqrt(len(per_seed))
            np.testing.assert_allclose([row.regret_ci_low, row.regret_ci_high],
                                       [per_seed.mean() - h, per_seed.mean() + h], rtol=1e-6, atol=1e-9)
    # the realised oracle (best library policy per human, same seeds): its regret is 0, and methods that keep
    # one policy per human never have negative mean regret (adaptive ones can beat it by switching within a
    # human's segment; the report's sanity panel flags that)
    w = written.set_index(["scenario", "method"]).mean_regret
    assert (w.xs("oracle", level="method").abs() < 1e-9).all()
    single = written[written.method.isin(["fixed", "reactive"]) & ~written.scenario.str.contains("drift")]
    assert (single.mean_regret >= -1e-6).all(), single[["scenario", "method", "mean_regret"]]


def test_regret_curve_lines_are_the_moving_average_of_the_table(run):
    ev = run.evaluation
    w = 2
    fig = F.regret_curves(ev, window=w)
    scenarios = F.ordered(ev.scenario, F.SCENARIO_ORDER)
    ax = fig.axes[0]  # first metric (regret) of the first scenario
    lines = {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}
    d0 = ev[ev.scenario == scenarios[0]]
    shown = [m for m in d0.method.unique() if m in F.MAIN_METHODS]
    twins = {m for g in F.identical_methods(d0[d0.method.isin(shown)]).get(scenarios[0], []) for m in g}
    assert set(lines) - {"type switch"} == set(shown), "the main panel shows EI, the baselines and the oracle"
    for method in shown:
        d = d0[d0.method == method].sort_values(["seed", "task"])
        ma = d.groupby("seed").regret.transform(lambda s: s.rolling(w, min_periods=1).mean())
        expected = ma.groupby(d.task).mean()
        x, y = lines[method].get_data()
        if method in twins:  # identical methods are drawn offset, never on top of each other
            assert 0 < np.max(np.abs(np.asarray(x) - expected.index.to_numpy())) <= 0.15
        else:
            np.testing.assert_allclose(x, expected.index.to_numpy())
        np.testing.assert_allclose(y, expected.to_numpy(), rtol=1e-6, atol=1e-9, err_msg=method)
    styles = {(str(lines[m].get_linestyle()), lines[m].get_marker()) for m in shown}
    assert len(styles) == len(shown), "every method needs its own line style (identical lines stay visible)"
    tw = [m for m in shown if m in twins]
    assert len({str(lines[m].get_linestyle()) for m in tw}) == len(tw), "identical methods need distinct dashes"
    switches = sorted(t for t in d0.loc[d0.switch, "task"].unique() if t > d0.task.min())
    vlines = sorted(ln.get_xdata()[0] + 0.5 for ln in ax.get_lines() if ln.get_linestyle() == "--"
                    and ln.get_label() not in shown and len(set(np.atleast_1d(ln.get_xdata()))) == 1)
    assert vlines == switches, "type switches must be marked where the table says switch"


def test_moving_average_and_bands_match_pandas_rolling_and_mean_ci():
    """The vectorised helpers behind the curves: pandas' rolling(min_periods=1) per group (NaNs skipped, an
    all-NaN window stays NaN) and mean_ci per task (non-finite values dropped, one value: no interval)."""
    rng = np.random.default_rng(3)
    rows = [(sc, m, s, t) for sc in ("a", "b") for m in ("x", "y") for s in range(3) for t in range(7)]
    df = pd.DataFrame(rows, columns=["scenario", "method", "seed", "task"]).sample(frac=1.0, random_state=1)
    df["v"] = rng.normal(size=len(df))
    df.loc[df.index[:9], "v"] = np.nan
    df.loc[(df.scenario == "a") & (df.method == "x") & (df.seed == 0) & (df.task <= 2), "v"] = np.nan
    for w in (1, 3, 10):
        got = F.moving_average(df, "v", w)
        d = df.sort_values(["scenario", "method", "seed", "task"])
        want = d.groupby(["scenario", "method", "seed"])["v"].transform(
            lambda s: s.rolling(w, min_periods=1).mean()).reindex(df.index)
        np.testing.assert_allclose(got.to_numpy(), want.to_numpy(), rtol=1e-12, atol=1e-12, equal_nan=True)
        assert got.isna().sum() >= 1  # the all-NaN start of one group stays NaN
    d = df[(df.scenario == "a") & (df.method == "x")].copy()
    d.loc[d.index[0], "v"] = np.inf
    b = F._band(d, "v", bounds=(-0.5, np.inf))
    for _, r in b.iterrows():
        m, lo, hi = F.mean_ci(d.loc[d.task == r.task, "v"], bounds=(-0.5, np.inf))
        np.testing.assert_allclose([r["mean"], r.lo, r.hi], [m, lo, hi], rtol=1e-12, atol=1e-12, equal_nan=True)
        assert r.n == int((d.task == r.task).sum())
    with pytest.raises(ValueError, match="window"):
        F.moving_average(df, "v", 0)


def test_report_png_saving_gives_savefig_pixels(run):
    """pipelines.report.save_png places the constrained layout once and saves without the engine: the pixels of a
    plain savefig (a figure with a colour bar, an outside legend and rotated labels)."""
    import io

    from PIL import Image

    from pipelines.report import save_png

    a, b = io.BytesIO(), io.BytesIO()
    F.library_heatmap(run.tasks).savefig(a, dpi=72)
    fig = F.library_heatmap(run.tasks)
    save_png(fig, b, dpi=72)
    assert fig.get_layout_engine() is None or fig.get_layout_engine().__class__.__name__ == "PlaceHolderLayoutEngine"
    pa, pb = (np.asarray(Image.open(x)) for x in (a, b))
    assert pa.shape == pb.shape and np.array_equal(pa, pb)


def test_figures_label_their_axes_and_have_legends(run):
    figs, tables = F.all_figures(run)
    assert set(figs) == set(F.FIGURES) and set(tables) == {"regret_by_method", "short_term_tests"}
    for name, fig in figs.items():
        visible = [a for a in fig.axes if a.get_visible() and a.get_label() != "<colorbar>"]
        assert visible, name
        for ax in visible:
            if ax.has_data():  # an axis sharing its y axis with a labelled one needs no label of its own
                group = ax.get_shared_y_axes().get_siblings(ax)
                assert any(a.get_ylabel() for a in group), f"{name}: an axis without a y label"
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


def test_long_term_intervals_respect_each_metrics_range(run):
    fig = F.long_term(run.evaluation, window=2)
    for ax in fig.axes:
        label = ax.get_ylabel()
        polys = [c for c in ax.collections if hasattr(c, "get_paths") and c.get_paths()]
        ys = np.concatenate([p.vertices[:, 1] for c in polys for p in c.get_paths()]) if polys else np.array([])
        if not ys.size:
            continue
        if label.startswith(("success rate", "human contribution", "task efficiency")):
            assert ys.min() >= -1e-9 and ys.max() <= 1 + 1e-9, label
        if label.startswith("warnings"):
            assert ys.min() >= -1e-9, label


def test_short_term_medians_are_drawn_visibly(run):
    fig, table = F.short_term(run.short_term)
    ax = fig.axes[0]
    meds = [ln for ln in ax.get_lines() if ln.get_linewidth() >= 2 and ln.get_color() == "black"]
    assert len(meds) >= len(F.CONTROLLERS)
    y = sorted(float(ln.get_ydata()[0]) for ln in meds[:len(F.CONTROLLERS)])
    assert y == sorted(table.set_index("metric").loc["task_success", [f"median_{c}" for c in F.CONTROLLERS]])


def test_belief_and_why_figures_show_the_logged_numbers(run):
    ev = run.evaluation
    fig = F.type_belief(ev)
    img = np.asarray(fig.axes[0].get_images()[0].get_array())
    d = ev[(ev.scenario == "known") & (ev.method == "ei") & (ev.seed == ev.seed.min())].sort_values("task")
    np.testing.assert_allclose(img, np.stack(list(d.type_belief)).T, rtol=1e-6)
    fig = F.why_policy(ev)
    picks = fig.axes[0].collections[0].get_offsets()
    np.testing.assert_array_equal(np.asarray(picks)[:, 1], d.policy_id.to_numpy())
    np.testing.assert_array_equal(np.stack(list(d.scores)).argmax(1), d.policy_id.to_numpy())
    fig = F.state_belief(run.steps)
    assert fig.axes[0].get_yticklabels()[0].get_text() == "TaskHuman"


def _toy_eval(**over):
    rows = []
    for m, u, p in (("ei", 5.0, 0), ("fixed", 4.0, 1), ("reactive", 4.0, 1), ("oracle", 6.0, 0)):
        for seed in (0, 1):
            for t in range(2):
                rows.append(dict(scenario="known", method=m, seed=seed, task=t, policy_id=p,
                                 policy="reactive" if p == 1 else "base", utility=u, regret=6.0 - u))
    df = pd.DataFrame(rows)
    for k, v in over.items():
        df.loc[df.method == k, ["utility", "regret"]] = v
    return df


def test_sanity_checks_flag_what_looks_wrong():
    from fabric_jax.analysis.summary import sanity_checks

    ok = {c.name: c for c in sanity_checks(_toy_eval(), export_excluded=[])}
    assert ok["mean regret >= 0"].ok and ok["the oracle is not beaten"].ok
    assert ok["the proposed method (ei) beats the baselines"].ok
    assert not ok["methods differ"].ok and "fixed = reactive" in ok["methods differ"].detail
    assert ok["what was evaluated is exported"].ok
    bad = {c.name: c for c in sanity_checks(_toy_eval(ei=(3.0, 7.0), fixed=(7.5, -1.5)), export_excluded=["reactive"])}
    assert not bad["mean regret >= 0"].ok and "known/fixed -1.5" in bad["mean regret >= 0"].detail
    assert not bad["the oracle is not beaten"].ok
    assert not bad["the proposed method (ei) beats the baselines"].ok
    assert not bad["what was evaluated is exported"].ok and "reactive" in bad["what was evaluated is exported"].detail
