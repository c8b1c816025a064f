"""The fidelity stage and its measurement of the simulation study (small sizes; the targets' values are the
benchmark's business, here the machinery: every target present, consistent with the tables it comes from)."""

import json

import jax
import numpy as np
import pandas as pd
import pytest

from fabric_jax.fidelity.report import TARGET_COLUMNS, per_type_table, simulation_study_fidelity, target_table
from fabric_jax.fidelity.short_term import TARGETS_USER_STUDY, paired_tests
from fabric_jax.sim import study as st
from fabric_jax.sim.params import default_env_params
from test_abps_library import cheap_solve
from tests.fixtures_tiny_run import tiny_run  # noqa: F401  (shared session fixture)


@pytest.fixture(scope="module")
def sim_small():
    S = st.simulation_study(n_tasks=3, max_steps=12, solve_fn=cheap_solve)
    return S, simulation_study_fidelity(jax.random.PRNGKey(0), S, default_env_params(S.scenario), n_seeds=1)


def test_simulation_study_fidelity_covers_every_cell_and_target(sim_small):
    S, f = sim_small
    assert f["histograms"].shape == (14, 10, 64) and f["mu"].shape == (10, 14)
    np.testing.assert_allclose(f["histograms"].sum(-1), 1.0, atol=1e-9)
    assert np.all(np.asarray(f["n_steps"]) >= 3)  # at least one decision step per package
    assert set(f["targets"]) == {"tv_heldout", "spearman", "reactive_best_types", "base_minus_random",
                                 "type_separation"}
    assert 0 <= f["tv_heldout"] <= 1 and -1 <= f["spearman"] <= 1 and 0 <= f["type_separation"] <= 1
    assert f["ref_reactive_best_types"] == 0
    pt = per_type_table(f)
    assert list(pt.type) == list(S.type_names) and pt.tv_heldout.between(0, 1).all()
    assert set(pt.best_policy) <= set(S.policy_names)


def test_target_table_marks_met_consistently(sim_small):
    _, f = sim_small
    tt = target_table(f)
    assert list(tt.columns) == list(TARGET_COLUMNS) and len(tt) == 5
    for _, r in tt.iterrows():
        assert r.met == (r.ours <= r.threshold if r.op == "<=" else r.ours >= r.threshold), r.target


def test_two_seeds_give_the_sampling_floor_and_the_target_table_names_it(sim_small):
    S, one = sim_small
    assert "tv_floor" not in one  # one run per cell: no halves to compare

    def two_seeds(key, *args, n_seeds):  # two runs of the compiled one-seed shape, as one two-seed summary
        a, b = (st.run_study(k, *args, n_seeds=1) for k in jax.random.split(key))
        pair = ("policy_id", "type_id", "seed")  # per pair; every other field has a leading settings axis
        both = {f: np.concatenate([getattr(a, f), getattr(b, f)], axis=0 if f in pair else 1) for f in a._fields}
        return a._replace(**{**both, "seed": np.concatenate([a.seed, b.seed + 1])})

    f = simulation_study_fidelity(jax.random.PRNGKey(1), S, default_env_params(S.scenario), n_seeds=2, run=two_seeds)
    # 3 packages per run are a small sample: sampling alone keeps it well away from a 50-task reference, but not
    # further than the two runs' own halves (scaled by sqrt(3 + 3) / sqrt(50) < 1)
    assert 0 < f["tv_floor"] < f["tv_heldout"] <= 1
    note = target_table(f).set_index("target").loc["tv_heldout", "note"]
    assert "sampling alone gives" in note and f"{f['tv_floor']:.3g}" in note


def test_fidelity_stage_writes_every_user_study_target(tiny_run):  # noqa: F811
    d = tiny_run / "fidelity"
    tt = pd.read_parquet(d / "fidelity.parquet")
    assert list(tt.columns) == list(TARGET_COLUMNS)
    assert set(tt[tt.setting == "user_study"].target) == {k for k, _ in TARGETS_USER_STUDY}
    doc = json.loads((d / "fidelity.json").read_text())
    assert len(doc["targets"]) == len(tt)
    short = pd.read_parquet(d / "short_term.parquet")
    assert set(short.controller) == {"proactive", "reactive", "alone"}
    assert (short[short.controller == "alone"].robot_placements == 0).all()
    # the paired table is recomputable from the short-term table
    again = paired_tests(short).set_index("metric")
    paired = pd.read_parquet(d / "paired.parquet")
    pr = paired[(paired.a == "proactive") & (paired.b == "reactive")].set_index("metric")
    np.testing.assert_allclose(pr.wilcoxon_p, again.wilcoxon_p.loc[pr.index])
    rep = tiny_run / "report" / "report.html"
    assert "Fidelity targets" in rep.read_text(encoding="utf-8")
    assert (tiny_run / "report" / "fidelity.png").stat().st_size > 5000
