"""Pipeline plumbing: typed configs fail at start, stages cache/recompute/resume, sweeps collect."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from pipelines import engine
from pipelines.app import CONF_DIR
from pipelines.collect import collect

REPO = Path(__file__).resolve().parents[1]


def _compose(overrides=()):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def test_default_config_composes_with_every_group():
    cfg = _compose()
    for section in ("model", "humans", "solver", "library", "sim", "abps", "scenario", "fit", "distributed"):
        assert section in cfg, section
    assert cfg.sim.backend == "event" and cfg.model.name == "user_study"


def test_paper_experiment_sets_the_paper_scale():
    cfg = _compose(["experiment=paper"])
    assert (cfg.library.k, cfg.abps.n_tasks, cfg.sim.backend) == (20, 90, "mjx")
    assert cfg.humans.known


@pytest.mark.parametrize("override, needle", [
    ("library.kk=3", "kk"),            # misspelt key
    ("library.k=three", "three"),      # wrong type
    ("solver.n_beliefs=1.5", "1.5"),   # float for int
])
def test_wrong_key_or_type_fails_at_start_naming_it(override, needle):
    with pytest.raises(ConfigCompositionException) as e:
        _compose([override])
    text = str(e.value) + str(e.value.__cause__)
    assert needle in text


def test_cli_misspelt_key_exits_nonzero_before_any_stage(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pipelines.train", "humans.n_unknwn=3", f"hydra.run.dir={tmp_path}"],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert "n_unknwn" in r.stderr
    assert not any(tmp_path.glob("humans*")), "no stage may start on a bad config"


# --------------------------------------------------------------------------- engine semantics

CALLS: list[str] = []


@pytest.fixture()
def toy_stages():
    saved = engine.stages()

    @engine.register("toy_a", sections=("a",))
    def _a(ctx):
        CALLS.append("a")
        (ctx.out / "a.json").write_text(json.dumps({"v": ctx.cfg.a * 2}))
        return {"v": ctx.cfg.a * 2}

    @engine.register("toy_b", sections=("b",), upstream=("toy_a",))
    def _b(ctx):
        CALLS.append("b")
        v = json.loads((ctx.inputs["toy_a"] / "a.json").read_text())["v"]
        if ctx.cfg.get("explode"):
            raise RuntimeError("boom mid-stage")
        (ctx.out / "b.json").write_text(json.dumps({"v": v + ctx.cfg.b}))
        return {"v": v + ctx.cfg.b}

    CALLS.clear()
    yield
    engine._REGISTRY.clear()
    engine._REGISTRY.update(saved)


def test_rerun_reuses_and_a_changed_section_recomputes_only_downstream(tmp_path, toy_stages):
    cfg = OmegaConf.create({"a": 1, "b": 10})
    engine.run_stage("toy_b", cfg, tmp_path)
    assert CALLS == ["a", "b"]
    engine.run_stage("toy_b", cfg, tmp_path)
    assert CALLS == ["a", "b"], "same config: both stages reused"
    engine.run_stage("toy_b", OmegaConf.create({"a": 1, "b": 11}), tmp_path)
    assert CALLS == ["a", "b", "b"], "only b's section changed: a reused"
    engine.run_stage("toy_b", OmegaConf.create({"a": 2, "b": 11}), tmp_path)
    assert CALLS == ["a", "b", "b", "a", "b"], "a changed: b recomputed as its input changed"
    assert json.loads((tmp_path / "toy_b" / "b.json").read_text())["v"] == 15
    rec = json.loads((tmp_path / "toy_b" / engine.STAGE_RECORD).read_text())
    assert isinstance(rec["cpu_seconds"], float) and rec["cpu_seconds"] >= 0.0  # the process CPU time, beside wall


def test_a_failing_stage_leaves_finished_stages_and_the_previous_result(tmp_path, toy_stages):
    engine.run_stage("toy_b", OmegaConf.create({"a": 1, "b": 10}), tmp_path)
    with pytest.raises(RuntimeError, match="boom"):
        engine.run_stage("toy_b", OmegaConf.create({"a": 1, "b": 20, "explode": True}), tmp_path)
    assert json.loads((tmp_path / "toy_b" / "b.json").read_text())["v"] == 12, "old result untouched"
    assert (tmp_path / "toy_a" / "stage.json").exists()
    CALLS.clear()
    engine.run_stage("toy_b", OmegaConf.create({"a": 1, "b": 20}), tmp_path)
    assert CALLS == ["b"]
    assert not list(tmp_path.glob(".toy_b.partial-*")), "the interrupted attempt is cleaned up"


# --------------------------------------------------------------------------- a real run killed mid-stage

TINY = ["humans.known=false", "humans.n_unknown=2", "humans.likelihood_episodes=4", "library.n_candidates=3",
        "library.n_eval_humans=2", "library.eval_tasks=1", "library.k=3", "solver.n_beliefs=16",
        "solver.n_alphas=16", "solver.max_iter=10", "sim.max_steps_per_task=32", "abps.n_tasks=1", "progress=false"]


def _run(out: Path, *extra, wait=True):
    cmd = [sys.executable, "-m", "pipelines.abps_models", *TINY, *extra, f"hydra.run.dir={out}"]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    if wait:
        r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600, env=env)
        assert r.returncode == 0, r.stderr[-3000:]
        return r
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)


def test_killed_mid_stage_resumes_and_equals_an_uninterrupted_run(tmp_path):
    killed = tmp_path / "killed"
    p = _run(killed, wait=False)
    deadline = time.time() + 400
    while time.time() < deadline and not list(killed.glob(".library.partial-*")):
        assert p.poll() is None, f"run ended before the library stage: {p.stderr.read()[-2000:]}"
        time.sleep(0.2)
    assert list(killed.glob(".library.partial-*")), "never reached the library stage"
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    assert (killed / "humans" / "stage.json").exists() and not (killed / "library").exists()

    r = _run(killed)
    log = r.stdout + r.stderr
    assert "stage humans       reused" in log, "the finished stage survives the kill"
    assert "discarding interrupted attempt" in log
    clean = tmp_path / "clean"
    _run(clean)
    for rel in ("humans/types.parquet", "humans/likelihood.parquet", "library/report.parquet",
                "abps_models/tasks.parquet", "abps_models/performance.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(killed / rel), pd.read_parquet(clean / rel))
    assert not list(killed.glob(".*partial-*"))


# --------------------------------------------------------------------------- sweep table


def test_collect_builds_one_row_per_job_with_overrides_and_summaries(tmp_path):
    for n, k in ((0, 3), (1, 5)):
        job = tmp_path / str(n)
        (job / ".hydra").mkdir(parents=True)
        (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([f"library.k={k}", "seed=1"]))
        (job / "library").mkdir()
        (job / "library" / "stage.json").write_text(json.dumps({"summary": {"entries": k, "names": ["x"]}}))
        (job / "evaluate").mkdir()
        pd.DataFrame({"method": ["ei", "ei", "random"], "regret": [1.0, 3.0, 5.0 + k]}).to_parquet(
            job / "evaluate" / "evaluation.parquet")
    t = collect(tmp_path)
    assert list(t["library.k"]) == [3, 5]  # override values typed as YAML reads them
    assert list(t["library/entries"]) == [3, 5]
    assert list(t["regret/ei"]) == [2.0, 2.0] and list(t["regret/random"]) == [8.0, 10.0]
    assert "library/names" not in t, "non-scalar summaries are left out"
    assert (tmp_path / "sweep.parquet").exists()


def test_collect_refuses_a_directory_without_jobs(tmp_path):
    with pytest.raises(FileNotFoundError, match="no sweep jobs"):
        collect(tmp_path)


def test_paper_experiment_evaluates_in_the_world_fitted_to_its_mjx_grid():
    cfg = _compose(["experiment=paper"])
    assert cfg.abps.evaluation == "event_mjx" and cfg.sim.backend == "mjx"
    assert cfg.fidelity.backend == "event"  # the calibrated backend the fidelity targets are measured on
    assert (cfg.sim.physics_solver, cfg.sim.physics_substeps, cfg.abps.mjx_rounds) == ("CG", 10, 2)
    assert _compose().fidelity.backend is None  # elsewhere: sim.backend


def test_fidelity_backend_is_checked_at_start():
    from pipelines.fidelity_conf import check

    assert any("fidelity.backend" in p for p in check(_compose(["fidelity.backend=physx"])))
    assert not check(_compose(["fidelity.backend=mjx"]))


def test_evaluate_event_mjx_runs_the_event_backend_in_the_abps_models_world(tmp_path):
    from fabric_jax.sim.params import load_env_params, save_env_params
    from pipelines import common
    from pipelines.abps_models import EVENT_WORLD
    from pipelines.evaluate import world

    cfg = _compose(["sim=mjx", "abps.evaluation=event_mjx"])
    base = common.event_params(cfg)
    fitted = base.replace(event=base.event.replace(wait_time=base.event.wait_time + 7.0),
                          decision_latency=base.decision_latency + 0.05)
    save_env_params(fitted, tmp_path / EVENT_WORLD)
    sim, ev = world(cfg, tmp_path)
    assert sim.backend == "event"
    assert float(ev.event.wait_time) == pytest.approx(float(base.event.wait_time) + 7.0)
    assert float(ev.decision_latency) == pytest.approx(float(base.decision_latency) + 0.05)
    assert float(load_env_params(tmp_path / EVENT_WORLD).event.wait_time) == pytest.approx(float(ev.event.wait_time))
    # sim: the configured backend and world, whatever the abps_models stage wrote
    sim2, ev2 = world(_compose(["sim=mjx"]), tmp_path)
    assert sim2.backend == "mjx" and float(ev2.event.wait_time) == pytest.approx(float(base.event.wait_time))


def test_evaluate_event_mjx_without_an_mjx_grid_names_the_missing_file(tmp_path):
    from pipelines.evaluate import world

    with pytest.raises(ValueError, match="event_world.json.*sim.backend=event"):
        world(_compose(["abps.evaluation=event_mjx"]), tmp_path)


def test_abps_evaluation_choices_are_checked_at_start():
    from pipelines.config import config_problems

    problems = config_problems(_compose(["abps.evaluation=mjx"]))
    assert any("abps.evaluation" in p and "mjx" in p for p in problems), problems
    assert not any("abps.evaluation" in p for p in config_problems(_compose(["experiment=paper"])))


def test_sim_physics_config_sets_the_mjx_scene_keeping_the_control_tick():
    from pipelines import common

    sc = common.scenario(_compose(["sim=mjx", "sim.physics_solver=CG", "sim.physics_substeps=5"]), n_tasks=1)
    assert (sc.scene.solver, sc.scene.n_substeps, sc.scene.timestep) == ("CG", 5, 0.02)
    assert sc.scene.control_dt == pytest.approx(0.1)
    default = common.scenario(_compose(), n_tasks=1).scene
    from fabric_jax.sim.scene import SceneConfig

    assert default == SceneConfig()  # the default physics: the scene every calibration was measured in
    study = common.scenario(_compose(["sim.setting=simulation_study", "sim.physics_substeps=5"]), n_tasks=1).scene
    assert study.tray_x == (0.0,) and study.n_substeps == 5


@pytest.mark.parametrize("override, needle", [("sim.physics_substeps=4", "sim.physics_substeps"),
                                              ("sim.physics_solver=PGS", "sim.physics_solver"),
                                              ("abps.mjx_rounds=-1", "abps.mjx_rounds")])
def test_sim_physics_and_rounds_are_checked_at_start(override, needle):
    from pipelines.config import config_problems

    assert any(needle in p for p in config_problems(_compose([override])))
