"""Test helpers for exported artefact directories: a fresh copy to damage, and checksums recomputed."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from fabric_jax.artifacts.export import manifest_digest, sha256_file


def copy_export(export: Path, tmp_path: Path) -> Path:
    """A copy of the export directory ``export`` under ``tmp_path`` (tests edit it freely)."""
    dst = tmp_path / "copy"
    shutil.copytree(export, dst)
    return dst


def rehash(path: Path) -> None:
    """Recompute every file checksum and the manifest's own, as an attacker (or a careless edit) would,
    so a deliberate content change gets past the checksum stage to the content checks."""
    m = json.loads((path / "manifest.json").read_text())
    for name in m["files"]:
        m["files"][name] = {"sha256": sha256_file(path / name), "bytes": (path / name).stat().st_size}
    m["manifest_sha256"] = manifest_digest(m)
    (path / "manifest.json").write_text(json.dumps(m))
