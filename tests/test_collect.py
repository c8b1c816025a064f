"""Sweep collection (pipelines.collect): typed overrides, no printed tables as columns, paired statistics
across configs on the same (scenario, seed) units, and the Markdown / LaTeX tables for a paper."""

import json

import numpy as np
import pandas as pd
import pytest
import yaml
from scipy import stats

from pipelines.collect import collect, paired_stats, paper_table, to_latex, to_markdown

SEEDS = 6


def _sweep(tmp_path, shifts=(0.0, -1.0, 0.0), seeds=(7, 7, 7)):
    rng = np.random.default_rng(0)
    base = rng.normal(5.0, 4.0, size=(2, SEEDS))  # (scenario, seed): the paired units
    for n, shift in enumerate(shifts):
        job = tmp_path / str(n)
        (job / ".hydra").mkdir(parents=True)
        (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([f"abps.hazard={0.1 * (n + 1):.1f}",
                                                                       f"seed={seeds[n]}", "scenario.types=[a,b]"]))
        (job / "evaluate").mkdir()
        (job / "evaluate" / "stage.json").write_text(json.dumps({"summary": {
            "rows": 10, "table": "scenario method regret\nknown ei 1.0\n", "note": "one line"}}))
        rows = []
        for i, sc in enumerate(("known", "drift")):
            for s in range(SEEDS):
                for t in range(3):  # the unit's mean over tasks is base + shift (+ 0 on average over t)
                    noise = (t - 1) * 0.5
                    jitter = 0.05 * (s - (SEEDS - 1) / 2) if shift else 0.0  # mean 0 over the seeds
                    rows.append(dict(scenario=sc, method="ei", seed=s, task=t,
                                     regret=base[i, s] + shift + jitter + noise))
                    rows.append(dict(scenario=sc, method="random", seed=s, task=t, regret=9.0))
        pd.DataFrame(rows).to_parquet(job / "evaluate" / "evaluation.parquet")
    return base


def test_collect_types_overrides_and_leaves_printed_tables_out(tmp_path, caplog):
    _sweep(tmp_path, seeds=(0, 1, 2))
    with caplog.at_level("WARNING", logger="fabric_jax.pipeline"):
        t = collect(tmp_path)
    assert "varies 'seed'" in caplog.text, "a sweep over seeds is not paired: collect says so"
    assert t["seed"].tolist() == [0, 1, 2] and pd.api.types.is_integer_dtype(t["seed"])
    assert pd.api.types.is_float_dtype(t["abps.hazard"])
    assert t["scenario.types"].tolist() == ["[a,b]"] * 3, "a list override stays its text"
    assert "evaluate/table" not in t and t["evaluate/note"].tolist() == ["one line"] * 3
    back = pd.read_parquet(tmp_path / "sweep.parquet")
    assert pd.api.types.is_integer_dtype(back["seed"])
    for f in ("sweep_stats.parquet", "sweep_table.md", "sweep_table.tex"):
        assert (tmp_path / f).is_file(), f


def test_paired_statistics_pair_the_same_seeds_across_configs(tmp_path):
    base = _sweep(tmp_path, shifts=(0.0, -1.0, 0.0))
    st = paired_stats(tmp_path).set_index(["job", "scenario"])
    # job 1 is the reference's units shifted by -1 (+- a small jitter) on every seed
    r = st.loc[("1", "known")]
    assert r.n_pairs == SEEDS and r.reference == "0"
    d = -1.0 + 0.05 * (np.arange(SEEDS) - (SEEDS - 1) / 2)
    np.testing.assert_allclose(r["diff"], -1.0, atol=1e-9)
    h = stats.t.ppf(0.975, SEEDS - 1) * d.std(ddof=1) / np.sqrt(SEEDS)
    np.testing.assert_allclose([r.diff_ci_low, r.diff_ci_high], [-1.0 - h, -1.0 + h], rtol=1e-6)
    np.testing.assert_allclose(r.wilcoxon_p, stats.wilcoxon(d).pvalue)
    np.testing.assert_allclose(r.ttest_p, stats.ttest_1samp(d, 0.0).pvalue, rtol=1e-6)
    # the mean's interval is the t-interval over seeds of the per-seed means
    m = base[0]
    h = stats.t.ppf(0.975, SEEDS - 1) * m.std(ddof=1) / np.sqrt(SEEDS)
    np.testing.assert_allclose([st.loc[("0", "known"), "ci_low"], st.loc[("0", "known"), "ci_high"]],
                               [m.mean() - h, m.mean() + h], rtol=1e-9)
    # an identical config: difference 0, p = 1
    same = st.loc[("2", "drift")]
    assert same["diff"] == pytest.approx(0.0, abs=1e-12) and same.wilcoxon_p == 1.0
    # an unpaired comparison would not see a shift this small against the seed spread; the paired one does
    assert stats.ttest_ind(base[0] + d, base[0]).pvalue > 0.2 and r.ttest_p < 1e-4


def test_paper_tables_in_markdown_and_latex(tmp_path):
    _sweep(tmp_path)
    paper = paper_table(paired_stats(tmp_path))
    md = to_markdown(paper)
    lines = md.strip().splitlines()
    assert lines[0].startswith("| config | scenario |") and set(lines[1]) <= set("|-")
    assert len(lines) == 2 + 3 * 2 and all(ln.count("|") == lines[0].count("|") for ln in lines)
    assert "ref." in md
    tex = to_latex(paper, caption="50% of the_regret")
    assert tex.startswith("\\begin{table}") and "\\toprule" in tex and "\\bottomrule" in tex
    assert "50\\% of the\\_regret" in tex and "abps.hazard=0.1" in tex
    body = [ln for ln in tex.splitlines() if ln.endswith("\\\\")]
    assert len(body) == 1 + 3 * 2 and all(ln.count("&") == len(paper.columns) - 1 for ln in body)


def test_paired_statistics_name_a_table_without_the_columns(tmp_path):
    job = tmp_path / "0"
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(["seed=1"]))
    (job / "evaluate").mkdir()
    pd.DataFrame({"method": ["ei"], "regret": [1.0]}).to_parquet(job / "evaluate" / "evaluation.parquet")
    with pytest.raises(ValueError, match=r"evaluation\.parquet: lacks columns \['scenario', 'seed'\]"):
        paired_stats(tmp_path)
    assert len(collect(tmp_path)) == 1, "collect still writes the sweep table"
