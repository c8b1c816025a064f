"""LICENSE, CITATION.cff and pyproject agree on the licence and the version."""

import tomllib
from pathlib import Path

import yaml

import fabric_jax

REPO = Path(__file__).resolve().parents[1]


def test_license_is_the_full_apache_2_text_pyproject_names():
    text = (REPO / "LICENSE").read_text()
    assert tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["license"] == "Apache-2.0"
    assert "Apache License" in text and "Version 2.0, January 2004" in text
    assert "END OF TERMS AND CONDITIONS" in text and "9. Accepting Warranty or Additional Liability" in text


def test_citation_matches_package_version_and_licence():
    cff = yaml.safe_load((REPO / "CITATION.cff").read_text(encoding="utf-8"))
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert cff["cff-version"] == "1.2.0"
    assert str(cff["version"]) == project["version"] == fabric_jax.__version__
    assert cff["license"] == project["license"]
    assert cff["preferred-citation"]["doi"] == "10.1145/3585276"
