"""Pipeline reliability (issue 15, items 7-9 and 12): the stage cache keys on input file contents and
verifies its outputs before reuse; bad configs and inputs fail at start, by config key, without a traceback."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from pipelines import config as pconfig
from pipelines import engine
from pipelines.app import CONF_DIR
from tests.fixtures_tiny_run import tiny_run  # noqa: F401  (shared session fixture)

REPO = Path(__file__).resolve().parents[1]
EXPERIMENTS = sorted(p.stem for p in (Path(CONF_DIR) / "experiment").glob("*.yaml"))  # paper, tiny, ...
CALLS: list[str] = []


def _compose(overrides=()):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides), return_hydra_config=True)


def _check(overrides) -> str:
    cfg = _compose(overrides)
    with pytest.raises(pconfig.ConfigError) as e:
        pconfig.check_config(cfg, cfg.hydra.runtime.choices.get("experiment"), CONF_DIR)
    return str(e.value)


# --------------------------------------------------------------------------- item 7: content-keyed cache


@pytest.fixture()
def file_stages():
    """toy_in reads the file named by cfg.src and writes out.json; toy_down reads toy_in's output."""
    saved = engine.stages()

    @engine.register("toy_in", sections=("src",))
    def _in(ctx):
        CALLS.append("in")
        text = Path(ctx.cfg.src).read_text()
        (ctx.out / "out.json").write_text(json.dumps({"n": len(text)}))
        return {"n": len(text)}

    @engine.register("toy_down", sections=("d",), upstream=("toy_in",))
    def _down(ctx):
        CALLS.append("down")
        if ctx.cfg.get("explode"):
            raise RuntimeError("boom")
        n = json.loads((ctx.inputs["toy_in"] / "out.json").read_text())["n"]
        (ctx.out / "down.json").write_text(json.dumps({"n": n + ctx.cfg.d}))
        return {}

    CALLS.clear()
    yield
    engine._REGISTRY.clear()
    engine._REGISTRY.update(saved)


def test_new_contents_behind_the_same_input_path_recompute(tmp_path, file_stages):
    src = tmp_path / "data.txt"
    src.write_text("abc")
    cfg = OmegaConf.create({"src": str(src), "d": 1})
    engine.run_stage("toy_down", cfg, tmp_path / "run")
    engine.run_stage("toy_down", cfg, tmp_path / "run")
    assert CALLS == ["in", "down"], "same contents: reused"
    src.write_text("abcdefg")  # same path, new data
    engine.run_stage("toy_down", cfg, tmp_path / "run")
    assert CALLS == ["in", "down", "in", "down"]
    assert json.loads((tmp_path / "run" / "toy_down" / "down.json").read_text())["n"] == 8
    rec = json.loads((tmp_path / "run" / "toy_in" / "stage.json").read_text())
    assert list(rec["input_files"]) == [str(src)] and len(rec["input_files"][str(src)]) == 64


@pytest.mark.parametrize("damage", ["overwrite", "truncate", "delete"])
def test_a_changed_output_is_detected_and_recomputed_with_a_warning(tmp_path, file_stages, caplog, damage):
    src = tmp_path / "data.txt"
    src.write_text("abc")
    cfg = OmegaConf.create({"src": str(src), "d": 1})
    run = tmp_path / "run"
    engine.run_stage("toy_down", cfg, run)
    out = run / "toy_in" / "out.json"
    good = out.read_bytes()
    if damage == "overwrite":
        out.write_text("this is not json")
    elif damage == "truncate":
        out.write_bytes(good[:3])
    else:
        out.unlink()
    with caplog.at_level(logging.WARNING, logger="fabric_jax.pipeline"):
        engine.run_stage("toy_down", cfg, run)
    assert CALLS == ["in", "down", "in"], "the damaged stage recomputes; identical bytes: downstream reused"
    assert out.read_bytes() == good
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and str(out) in warned[0] and "recomputing" in warned[0]


def test_a_stage_record_without_output_checksums_is_not_trusted(tmp_path, file_stages):
    src = tmp_path / "data.txt"
    src.write_text("abc")
    cfg = OmegaConf.create({"src": str(src), "d": 1})
    engine.run_stage("toy_in", cfg, tmp_path)
    rec_path = tmp_path / "toy_in" / "stage.json"
    rec = json.loads(rec_path.read_text())
    del rec["outputs"]
    rec_path.write_text(json.dumps(rec))
    engine.run_stage("toy_in", cfg, tmp_path)
    assert CALLS == ["in", "in"]


def test_a_failed_attempt_leaves_no_partial_directory(tmp_path, file_stages):
    src = tmp_path / "data.txt"
    src.write_text("abc")
    with pytest.raises(RuntimeError, match="boom"):
        engine.run_stage("toy_down", OmegaConf.create({"src": str(src), "d": 1, "explode": True}), tmp_path)
    assert not list(tmp_path.glob(".*partial-*"))
    assert (tmp_path / "toy_in" / "stage.json").exists() and not (tmp_path / "toy_down").exists()


def test_the_library_key_follows_the_contents_of_model_path(tmp_path):
    from fabric_jax.models.cassandra import write_pomdp
    from fabric_jax.models.library import base_apomdp
    from pipelines import app

    app.load_stages()
    lib = engine.stages()["library"]
    path = tmp_path / "base.pomdp"
    base = base_apomdp("user_study")
    write_pomdp(base, path)
    cfg = _compose([f"model.path={path}"])
    k1, _ = engine.stage_key(cfg, lib, {})
    assert engine.stage_key(cfg, lib, {})[0] == k1
    write_pomdp(base.replace(gamma=np.float64(0.9)), path)  # same path, other model
    assert engine.stage_key(cfg, lib, {})[0] != k1


def test_the_fit_stage_key_follows_new_data_at_the_same_path(tmp_path):
    from pipelines import app, fit

    path = tmp_path / "lab.csv"
    _table().to_csv(path, index=False)
    cfg = _compose([f"fit.inputs=[{path}]", "fit.fit_types=false"])
    app.load_stages()
    fit.register(cfg)
    stage = engine.stages()["fit"]
    key, record = engine.stage_key(cfg, stage, {})
    assert record["input_files"] == {str(path): engine.file_sha256(path)}
    assert engine.stage_key(cfg, stage, {})[0] == key, "same data: the next run reuses the stage"
    _table(observation=[0, 0, 0]).to_csv(path, index=False)  # new data at the same path
    assert engine.stage_key(cfg, stage, {})[0] != key, "new data: the next run recomputes"


# --------------------------------------------------------------------------- items 8, 9: config checked at start


def test_an_unknown_experiment_is_refused_listing_the_valid_ones():
    msg = _check(["experiment=tinyy"])
    assert "experiment=tinyy: no such experiment" in msg and f"valid experiments: {', '.join(EXPERIMENTS)})" in msg


def test_an_unknown_top_level_section_is_refused_listing_the_valid_ones():
    msg = _check(["+librar.k=3"])
    assert "'librar'" in msg and "valid sections: model, humans, solver, library" in msg


@pytest.mark.parametrize("override, needle", [
    ("abps.hazard=1.5", "abps.hazard=1.5: out of range (expected in [0, 1))"),
    ("library.k=0", "library.k=0: out of range (expected >= 1)"),
    ("sim.backend=foo", "sim.backend='foo': unknown (expected one of event, mjx)"),
    ("sim.recognition_accuracy=1.2", "sim.recognition_accuracy=1.2"),
    ("solver.tol=-1", "solver.tol=-1"),
    ("solver.grid=-2", "solver.grid=-2"),
    ("library.cluster=kmeans", "library.cluster='kmeans'"),
    ("solver.upper=hsvi", "solver.upper='hsvi': unknown (expected one of fib, sawtooth)"),
    ("fit.method=magic", "fit.method='magic'"),
    ("abps.methods=[ei,psychic]", "abps.methods: unknown method(s) 'psychic'"),
    ("model.path=/nonexistent/m.pomdp", "model.path='/nonexistent/m.pomdp': no such file"),
    ("fit.inputs=[/nonexistent/a.csv]", "fit.inputs[0]='/nonexistent/a.csv': no such file"),
    ("calibrate.shrink=2", "calibrate.shrink=2.0: out of range"),
    ("library.k=2", "library.k=2: leaves no room beside the named entries base, reactive (expected >= 3)"),
    ("library.n_candidates=3", "library.n_candidates=3: cannot fill library.k=8"),
])
def test_an_out_of_range_value_is_refused_by_its_config_key(override, needle):
    msg = _check([override])
    assert needle in msg
    assert "Scenario:" not in msg and "field '" not in msg


def test_every_problem_is_listed_and_the_shipped_configs_are_valid():
    msg = _check(["abps.hazard=1.5", "library.k=0", "sim.backend=foo"])
    assert "3 problems" in msg and all(k in msg for k in ("abps.hazard", "library.k", "sim.backend"))
    assert {"paper", "tiny"} <= set(EXPERIMENTS)
    for exp in (None, *EXPERIMENTS):
        cfg = _compose([] if exp is None else [f"experiment={exp}"])
        assert pconfig.config_problems(cfg, exp, CONF_DIR) == []


def _cli(module, *args, tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("HYDRA_FULL_ERROR", None)
    return subprocess.run([sys.executable, "-m", module, *args, f"hydra.run.dir={tmp_path}"], cwd=REPO,
                          capture_output=True, text=True, timeout=120, env=env)


def test_cli_bad_config_exits_2_with_the_message_and_no_traceback(tmp_path):
    r = _cli("pipelines.train", "experiment=tinyy", "abps.hazard=1.5", tmp_path=tmp_path)
    assert r.returncode == 2
    assert f"valid experiments: {', '.join(EXPERIMENTS)}" in r.stderr and "abps.hazard=1.5" in r.stderr
    assert "Traceback" not in r.stderr + r.stdout
    assert not [p for p in tmp_path.iterdir() if p.name not in (".hydra",) and not p.name.endswith(".log")], \
        "no stage may start"


# --------------------------------------------------------------------------- item 12: fit inputs


def _table(**cols):
    base = dict(sequence=[0, 0, 0], step=[0, 1, 2], action=["grasp", "grasp", "grasp"], observation=[1, 2, 0])
    base.update(cols)
    return pd.DataFrame(base)


@pytest.mark.parametrize("cols, needle", [
    (dict(observation=[1, 2.7, 0]), "row 1: observation 2.7 is neither a name nor an integer index"),
    (dict(observation=[1, np.nan, 0]), "row 1: observation nan"),
    (dict(action=[0, 1.5, 0]), "row 1: action 1.5"),
    (dict(step=[0, np.nan, 2]), "row 1: step nan is not an integer"),
    (dict(step=[0, 1.5, 2]), "row 1: step 1.5 is not an integer"),
    (dict(sequence=[0, np.nan, 0]), "row 1: sequence id is missing"),
])
def test_fit_refuses_fractional_or_missing_codes_and_steps(cols, needle):
    from fabric_jax.learning.data import sequences_from_table
    from fabric_jax.models.library import base_apomdp

    with pytest.raises(ValueError) as e:
        sequences_from_table(_table(**cols), base_apomdp("user_study"), source="t.csv")
    assert str(e.value).startswith("t.csv: ") and needle in str(e.value)


def test_fit_accepts_integral_floats():
    from fabric_jax.learning.data import sequences_from_table
    from fabric_jax.models.library import base_apomdp

    seqs = sequences_from_table(_table(observation=[1.0, 2.0, 0.0], step=[0.0, 1.0, 2.0]), base_apomdp("user_study"))
    assert np.asarray(seqs.obs)[0, :3].tolist() == [1, 2, 0]


@pytest.mark.parametrize("blob", [bytes(range(256)) * 8, b"PAR1garbagePAR1"])
def test_garbage_parquet_is_a_clear_error_naming_the_file(tmp_path, blob):
    from fabric_jax.learning.data import read_table

    p = tmp_path / "steps.parquet"
    p.write_bytes(blob)
    with pytest.raises(ValueError) as e:
        read_table(p)
    assert type(e.value) is ValueError, "not a raw pyarrow exception"
    assert str(e.value).startswith(f"{p}: cannot read step table")


def test_fit_cli_error_exits_2_with_the_message_and_no_traceback(tmp_path):
    bad = tmp_path / "codes.csv"
    _table(observation=[1, 2.7, 0]).to_csv(bad, index=False)
    r = _cli("pipelines.fit", f"fit.inputs=[{bad}]", "fit.method=em", tmp_path=tmp_path / "run")
    assert r.returncode == 2, r.stderr[-2000:]
    assert f"{bad}: row 1: observation 2.7" in r.stderr
    assert "Traceback" not in r.stderr + r.stdout
    assert not list((tmp_path / "run").glob(".*partial-*")), "the failed attempt is cleaned"


def _raw_decisions_mcap(path, payloads: list[bytes]):
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel(topic="/fabric/decisions", message_encoding="json", schema_id=0)
        for i, data in enumerate(payloads):
            w.add_message(ch, log_time=i, data=data, publish_time=i, sequence=i)
        w.finish()


@pytest.mark.parametrize("payload, needle", [
    (b'{"task": 0, "step": 1, "action": "idle", "obs_class": 0, "t": ' + b"9" * 5000 + b"}", "not a JSON object"),
    (b'{"task": 0, "step": 1, "action": "idle", "obs_class": 0, "t": "noon"}', "t 'noon' is not a number"),
    (b'{"task": 0, "step": 1, "action": "idle", "obs_class": 0, "t": 1' + b"0" * 400 + b"}", "out of range"),
    (b"[" * 100000 + b"]" * 100000, "not a JSON object"),
])
def test_a_hostile_runtime_recording_is_refused_naming_file_and_message(tmp_path, payload, needle):
    from fabric_jax.learning.mcap_input import table_from_mcap

    p = tmp_path / "rec.mcap"
    _raw_decisions_mcap(p, [payload])
    with pytest.raises(ValueError) as e:
        table_from_mcap(p)
    assert str(e.value).startswith(f"{p}: /fabric/decisions message 0: ") and needle in str(e.value)


# --------------------------------------------------------------------------- item 7 on a real run


def test_a_real_run_is_reused_whole_and_a_damaged_output_is_named(tiny_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    stages = [p.parent.name for p in sorted(run.glob("*/stage.json"))]
    assert {"humans", "library", "abps_models", "evaluate", "export", "report"} <= set(stages)
    for name in stages:  # every stage recorded checksums of what it wrote, and they match
        rec = json.loads((run / name / "stage.json").read_text())
        assert rec["outputs"] and engine.verify_outputs(run / name, rec) is None, name
    r = _cli("pipelines.train", "experiment=tiny", "progress=false", tmp_path=run)
    assert r.returncode == 0, r.stderr[-3000:]
    log = r.stdout + r.stderr
    assert all(f"stage {n:<12} reused" in log for n in stages) and "computing" not in log
    lib = run / "library" / "library.npz"
    lib.write_text("overwritten with text")
    steps = run / "abps_models" / "steps.parquet"
    steps.write_bytes(steps.read_bytes()[:100])
    for f, stage in ((lib, "library"), (steps, "abps_models")):
        why = engine.verify_outputs(run / stage, json.loads((run / stage / "stage.json").read_text()))
        assert why is not None and str(f) in why


def test_an_output_written_outside_the_run_dir_is_verified_too(tmp_path):
    saved = engine.stages()
    calls = []

    @engine.register("toy_ext", sections=("target",))
    def _ext(ctx):
        calls.append(1)
        t = Path(ctx.cfg.target)
        t.mkdir(parents=True, exist_ok=True)
        (t / "model.bin").write_bytes(b"\x01" * 64)
        ctx.add_output(t)
        return {}

    try:
        cfg = OmegaConf.create({"target": str(tmp_path / "elsewhere")})
        engine.run_stage("toy_ext", cfg, tmp_path / "run")
        rec = json.loads((tmp_path / "run" / "toy_ext" / "stage.json").read_text())
        assert str(tmp_path / "elsewhere" / "model.bin") in rec["outputs"]
        engine.run_stage("toy_ext", cfg, tmp_path / "run")
        assert calls == [1]
        (tmp_path / "elsewhere" / "model.bin").write_bytes(b"\x02" * 64)
        engine.run_stage("toy_ext", cfg, tmp_path / "run")
        assert calls == [1, 1] and (tmp_path / "elsewhere" / "model.bin").read_bytes() == b"\x01" * 64
    finally:
        engine._REGISTRY.clear()
        engine._REGISTRY.update(saved)
