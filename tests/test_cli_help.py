"""fabric-train's --help describes the app, stages and main keys; both CLIs' --version is fabric_jax's."""

import subprocess
import sys
from pathlib import Path

import fabric_jax
from fabric_jax.solvers.cli import main as solve_main
from pipelines.app import PIPELINE

REPO = Path(__file__).resolve().parents[1]


def _train(*args):
    r = subprocess.run([sys.executable, "-m", "pipelines.train", *args], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_train_help_names_the_app_every_stage_and_the_main_keys():
    out = _train("--help")
    assert "fabric-train (fabric_jax)" in out and "is powered by Hydra" not in out
    stages = out.split("== Stages (in order) ==")[1].split("==")[0]
    listed = [line.split()[0] for line in stages.strip().splitlines()]
    assert listed == [*PIPELINE, "fit"]
    for key in ("seed=", "run_name=", "library.k=", "scenario.n_tasks=", "experiment=tiny|paper"):
        assert key in out, key
    assert "experiment: paper, simulation_study, tiny" in out  # Hydra's config-group listing is kept


def test_train_version_is_fabric_jax_not_hydra():
    out = _train("--version")
    assert out.strip() == f"fabric-train (fabric_jax) {fabric_jax.__version__}"


def test_solve_version(capsys):
    assert solve_main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"fabric-solve (fabric_jax) {fabric_jax.__version__}"
