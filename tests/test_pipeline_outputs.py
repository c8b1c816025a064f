"""The default pipeline's stages end to end (tiny scale): every output exists, agrees with the others,
and the export drives the runtime."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd

from fabric_jax.abps.tables import EVALUATION_COLUMNS, SHORT_TERM_COLUMNS
from fabric_jax.artifacts.export import load_artifacts
from fabric_jax.sim.recording import read_recording
from tests.fixtures_tiny_run import REPO, tiny_run  # noqa: F401  (shared session fixture)

STAGES = ("humans", "library", "abps_models", "evaluate", "export", "report")


def test_every_stage_finished_with_a_record_of_its_config(tiny_run):
    for stage in STAGES:
        rec = json.loads((tiny_run / stage / "stage.json").read_text())
        assert rec["complete"] and rec["stage"] == stage
        assert "config" in rec and rec["key"]
    assert not list(tiny_run.glob(".*partial-*")), "no leftover temporary stage directories"


def test_library_keeps_the_named_entries_and_reaches_k(tiny_run):
    report = pd.read_parquet(tiny_run / "library" / "report.parquet")
    kept = report[report.kept]
    assert {"base", "reactive"} <= set(kept.name)
    assert len(kept) == 3  # experiment=tiny: library.k = 3
    assert report.reason.str.len().gt(0).all(), "every candidate says why it was kept or dropped"


def test_abps_models_match_the_task_table(tiny_run):
    tasks = pd.read_parquet(tiny_run / "abps_models" / "tasks.parquet")
    perf = pd.read_parquet(tiny_run / "abps_models" / "performance.parquet")
    mean = tasks.groupby(["type_id", "policy_id"]).utility.mean()
    got = perf.set_index(["type_id", "policy_id"]).mu
    np.testing.assert_allclose(got.loc[mean.index].to_numpy(), mean.to_numpy(), rtol=1e-5, atol=1e-4)
    assert tasks.groupby(["policy_id", "type_id"]).size().eq(4).all()  # abps.n_tasks = 4


def test_rollout_recording_reads_back_as_the_step_table(tiny_run):
    rec = read_recording(tiny_run / "abps_models" / "rollouts.mcap")
    steps = pd.read_parquet(tiny_run / "abps_models" / "steps.parquet")
    assert sorted(rec.pair.unique()) == [0, 1]  # sim.record_pairs = 2
    want = steps[steps.pair.isin([0, 1])].reset_index(drop=True)
    for col in ("pair", "task", "step", "robot_action", "obs_class", "true_state", "code9", "human_action"):
        np.testing.assert_array_equal(rec[col].to_numpy(), want[col].to_numpy(), err_msg=col)


def test_evaluation_tables_have_the_contract_columns_and_finite_numbers(tiny_run):
    ev = pd.read_parquet(tiny_run / "evaluate" / "evaluation.parquet")
    assert list(ev.columns) == list(EVALUATION_COLUMNS)
    assert set(ev.scenario) == {"known", "unknown", "drift"}
    assert np.isfinite(ev[["utility", "regret", "regret_model"]].to_numpy()).all()
    oracle = ev[ev.method == "oracle"]
    assert np.allclose(oracle.regret, 0.0), "the oracle's regret against itself is zero"
    st = pd.read_parquet(tiny_run / "evaluate" / "short_term.parquet")
    assert list(st.columns) == list(SHORT_TERM_COLUMNS)
    assert set(st.controller) == {"proactive", "reactive", "alone"}


def test_export_loads_and_the_runtime_answers_from_it(tiny_run):
    art = tiny_run / "export" / "artifacts"
    a = load_artifacts(art)
    assert "reactive" not in a.names and "base" in a.names
    assert a.abps["mu"].shape == (len(a.type_names), len(a.names))
    lines = "".join(json.dumps({"t": 0.5 * i, "obs": [True] + [bool(b) for b in bits]}) + "\n"
                    for i, bits in enumerate(([0] * 8, [0, 1] + [0] * 6, [0] * 6 + [1, 0])))
    r = subprocess.run([sys.executable, "-m", "fabric_jax.runtime", "--sync", str(art)], input=lines + "nope\n",
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    out = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(out) == 4 and "error" in out[-1]
    actions = set(a.models[0].actions)
    for o in out[:3]:
        assert o["action"] in actions and o["policy"] in a.names, o
