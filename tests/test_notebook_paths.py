"""The notebooks find the run directory from notebooks/ (where Jupyter starts them); their packages are an extra."""

import importlib.util
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _resolver():
    spec = importlib.util.spec_from_file_location("make_notebooks", REPO / "notebooks" / "make_notebooks.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ns = {"Path": Path, "RUN_DIR": "outputs/default"}
    exec(mod.RESOLVE, ns)  # the notebooks' own cell, not a copy of it
    return mod, ns


def test_every_notebook_resolves_the_run_dir_right_after_its_parameters():
    mod, _ = _resolver()
    for name, cells in mod.NOTEBOOKS.items():
        src = [c.source for c in cells]
        i = src.index(mod.PARAMS)
        assert src[i + 1] == mod.RESOLVE, name


def test_relative_run_dir_opened_from_notebooks_is_the_repository_one(monkeypatch, tmp_path):
    _, ns = _resolver()
    monkeypatch.chdir(REPO / "notebooks")
    assert ns["resolve_run_dir"]("outputs/default") == REPO / "outputs" / "default"
    # a relative path that exists under the working directory is taken from there
    (tmp_path / "myrun").mkdir()
    assert ns["resolve_run_dir"]("myrun", start=tmp_path) == tmp_path / "myrun"
    assert ns["resolve_run_dir"](str(tmp_path / "abs")) == tmp_path / "abs"
    with pytest.raises(FileNotFoundError, match="run directory 'outputs/default' not found"):
        ns["resolve_run_dir"]("outputs/default", start=tmp_path)


def test_notebooks_extra_has_what_the_notebooks_need():
    extra = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]["notebooks"]
    names = {e.split(">")[0].split("=")[0].split("[")[0] for e in extra}
    assert {"jupyter", "nbclient", "nbformat", "ipykernel"} <= names
