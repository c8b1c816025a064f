"""Every notebook in notebooks/ runs headless (nbclient) against a tiny pipeline run."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest

from tests.fixtures_tiny_run import REPO, tiny_run  # noqa: F401  (shared session fixture)

NOTEBOOK_DIR = REPO / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))


def test_there_are_notebooks_and_they_are_committed_without_outputs():
    assert len(NOTEBOOKS) >= 3, f"expected the analysis notebooks in {NOTEBOOK_DIR}"
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        for i, cell in enumerate(nb.cells):
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, f"{path.name} cell {i} has outputs"


def test_notebooks_are_what_the_generator_writes(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_notebooks", NOTEBOOK_DIR / "make_notebooks.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    written = {p.name: p for p in mod.write(tmp_path)}
    assert set(written) == {p.name for p in NOTEBOOKS}
    for path in NOTEBOOKS:
        assert nbformat.read(written[path.name], 4) == nbformat.read(path, 4), \
            f"{path.name} differs from notebooks/make_notebooks.py (rerun it)"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes_and_shows_figures(path: Path, tiny_run, monkeypatch):  # noqa: F811
    from nbclient import NotebookClient

    monkeypatch.setenv("FABRIC_RUN_DIR", str(tiny_run))
    nb = nbformat.read(path, as_version=4)
    # raises CellExecutionError (with the cell and traceback) on any error
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(REPO)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert images, f"{path.name} displayed no figure"
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert str(Path(tiny_run).resolve()) in text, f"{path.name} did not load the run given by FABRIC_RUN_DIR"
