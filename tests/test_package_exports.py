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


# Cross-package uses of underscore names still in the tree (none left); no new ones.
KNOWN_PRIVATE_USES: set = set()


def _package(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2])


def _private_uses(root):
    """(file, fabric_jax.pkg.module._name) for every underscore name a module takes from another package."""
    import ast

    found = set()
    for path in sorted((root / "fabric_jax").rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        me = _package(".".join(path.relative_to(root).with_suffix("").parts))
        tree = ast.parse(path.read_text(encoding="utf-8"))
        modules = {}  # local name -> fabric_jax module it is bound to
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("fabric_jax"):
                for a in node.names:
                    modules[a.asname or a.name] = f"{node.module}.{a.name}"
                    if a.name.startswith("_") and not a.name.startswith("__") and _package(node.module) != me:
                        found.add((rel, f"{node.module}.{a.name}"))
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.attr.startswith("_")
                    and not node.attr.startswith("__") and node.attr not in ("_replace", "_asdict", "_fields")):
                src = modules.get(node.value.id)
                if src and _package(src) != me:
                    found.add((rel, f"{src}.{node.attr}"))
    return found


def test_no_new_underscore_names_taken_across_packages():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    new = _private_uses(root) - KNOWN_PRIVATE_USES
    assert not new, f"modules import another package's private names (make them public): {sorted(new)}"
