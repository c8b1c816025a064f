"""The example models shipped with the package: found by name, equal to the benchmark files, packaged."""

import fnmatch
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fabric_jax.models import examples
from fabric_jax.models.io import load_model

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", list(examples.EXAMPLES))
def test_example_is_the_sarsop_tiger(name, bench_dir):
    """Each shipped tiger file defines exactly the numbers of the SARSOP benchmark Tiger.pomdp."""
    m, ref = load_model(examples.path(name)), load_model(bench_dir / "Tiger.pomdp")
    for f in ("T", "O", "R", "b0", "gamma"):
        assert np.array_equal(np.asarray(getattr(m, f)), np.asarray(getattr(ref, f))), f
    assert (m.states, m.actions, m.observations) == (ref.states, ref.actions, ref.observations)


def test_module_prints_paths_and_refuses_unknown_names(capsys):
    assert examples.main(["tiger"]) == 0
    assert Path(capsys.readouterr().out.strip()) == examples.path("tiger")
    assert examples.main([]) == 0
    assert capsys.readouterr().out.count("\n") == len(examples.EXAMPLES)
    assert examples.main(["hallway"]) == 2
    assert "unknown example 'hallway'; known: tiger" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown example"):
        examples.path("nope")


def test_examples_and_py_typed_are_package_data():
    """pyproject's package-data patterns cover every shipped example file and py.typed."""
    pats = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["fabric_jax"]
    pkg = REPO / "fabric_jax"
    files = [p.relative_to(pkg).as_posix() for p in (pkg / "models/data/examples").iterdir()] + ["py.typed"]
    assert (pkg / "py.typed").is_file()
    for f in files:
        assert any(fnmatch.fnmatch(f, p) for p in pats), f"{f} not matched by package-data {pats}"
