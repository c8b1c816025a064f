"""Curated package exports: every name in a package's __all__ resolves to a public object of the
module that defines it, and importing one submodule does not load the package's other exports."""

import importlib
import subprocess
import sys

import pytest

PACKAGES = ["fabric_jax", "fabric_jax.models", "fabric_jax.abps", "fabric_jax.learning", "fabric_jax.runtime"]


@pytest.mark.parametrize("name", PACKAGES)
def test_every_exported_name_resolves(name):
    pkg = importlib.import_module(name)
    assert pkg.__all__, name
    for attr in pkg.__all__:
        obj = getattr(pkg, attr)
        assert obj is not None, (name, attr)
        assert not attr.startswith("_") or attr == "__version__", (name, attr)
    with pytest.raises(AttributeError, match="no attribute"):
        getattr(pkg, "no_such_name")


def test_exports_are_lazy():
    code = ("import sys, fabric_jax.models.observations; "
            "bad = [m for m in ('fabric_jax.models.io', 'fabric_jax.models.generators', 'fabric_jax.abps') "
            "if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
