"""Stage engine: cached, atomic, resumable pipeline stages inside a Hydra run directory.

Each stage writes into ``<run_dir>/<stage>/``. It is computed in a temporary
sibling directory and renamed into place only when complete, together with a
``stage.json`` record of the config sections it depends on, their hash and the
hashes of the stages upstream. A rerun reuses a stage whose key is unchanged;
a changed config section recomputes that stage and everything downstream; an
interrupted run leaves only a ``.partial`` directory, which the next run
discards before recomputing that stage — finished stages are never lost.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

log = logging.getLogger("fabric_jax.pipeline")

STAGE_RECORD = "stage.json"


@dataclass(frozen=True)
class Stage:
    name: str
    sections: tuple[str, ...]  # config sections the stage's result depends on
    upstream: tuple[str, ...]  # stages whose outputs it reads
    compute: Callable[["StageContext"], dict | None]


@dataclass
class StageContext:
    """What a stage's compute function gets: its config, its output dir, its inputs' dirs."""

    cfg: DictConfig
    out: Path
    inputs: dict[str, Path]
    run_dir: Path

    @property
    def progress(self) -> bool:
        return bool(self.cfg.get("progress", True))


_REGISTRY: dict[str, Stage] = {}


def register(name: str, sections: tuple[str, ...], upstream: tuple[str, ...] = ()):
    """Decorator registering ``compute(ctx) -> summary dict`` as a stage."""

    def deco(fn):
        _REGISTRY[name] = Stage(name, tuple(sections), tuple(upstream), fn)
        return fn

    return deco


def stages() -> dict[str, Stage]:
    return dict(_REGISTRY)


def _section(cfg: DictConfig, name: str) -> Any:
    node = OmegaConf.select(cfg, name)
    if OmegaConf.is_config(node):
        return OmegaConf.to_container(node, resolve=True)
    return node


def stage_key(cfg: DictConfig, stage: Stage, upstream_keys: dict[str, str]) -> tuple[str, dict]:
    """Hash of the stage's config sections and its upstream keys."""
    record = {
        "stage": stage.name,
        "config": {s: _section(cfg, s) for s in stage.sections},
        "upstream": {u: upstream_keys[u] for u in stage.upstream},
    }
    blob = json.dumps(record, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16], record


def _read_record(path: Path) -> dict | None:
    try:
        return json.loads((path / STAGE_RECORD).read_text())
    except (OSError, ValueError):
        return None


def _discard(path: Path) -> None:
    if path.exists():
        shutil.rmtree(path, ignore_errors=True)


def run_stage(name: str, cfg: DictConfig, run_dir: Path, _keys: dict[str, str] | None = None) -> dict[str, str]:
    """Ensure ``name`` and everything upstream is finished and current; return stage keys."""
    keys = {} if _keys is None else _keys
    if name in keys:
        return keys
    if name not in _REGISTRY:
        raise KeyError(f"unknown stage {name!r}; stages: {', '.join(_REGISTRY)}")
    stage = _REGISTRY[name]
    for up in stage.upstream:
        run_stage(up, cfg, run_dir, keys)
    key, record = stage_key(cfg, stage, keys)
    out = run_dir / name
    old = _read_record(out)
    if old is not None and old.get("key") == key and old.get("complete"):
        log.info("stage %-12s reused (key %s)", name, key)
        keys[name] = key
        return keys
    for stale in run_dir.glob(f".{name}.partial-*"):
        log.info("stage %-12s discarding interrupted attempt %s", name, stale.name)
        _discard(stale)
    tmp = run_dir / f".{name}.partial-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    ctx = StageContext(cfg=cfg, out=tmp, inputs={u: run_dir / u for u in stage.upstream}, run_dir=run_dir)
    reason = "new" if old is None else "config changed"
    log.info("stage %-12s computing (%s, key %s)", name, reason, key)
    t0 = time.perf_counter()
    summary = stage.compute(ctx) or {}
    record.update(key=key, complete=True, seconds=round(time.perf_counter() - t0, 3),
                  finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"), summary=summary)
    (tmp / STAGE_RECORD).write_text(json.dumps(record, indent=2, sort_keys=True, default=str))
    trash = run_dir / f".{name}.old-{uuid.uuid4().hex[:8]}"
    if out.exists():
        os.replace(out, trash)
    os.replace(tmp, out)
    _discard(trash)
    log.info("stage %-12s done in %.1f s", name, record["seconds"])
    keys[name] = key
    return keys


def stage_summary(run_dir: Path, name: str) -> dict:
    rec = _read_record(run_dir / name)
    return {} if rec is None else rec.get("summary", {})
