"""Stage engine: cached, atomic, resumable pipeline stages inside a Hydra run directory.

Each stage writes into ``<run_dir>/<stage>/``. It is computed in a temporary
sibling directory and renamed into place only when complete, together with a
``stage.json`` record of the config sections it depends on, the SHA-256 of every
input file those sections name (``fit.inputs``, ``model.path``, ... : any string that
is an existing file), the identities of the stages upstream, and the size and SHA-256
of every file the stage wrote. A rerun reuses a stage whose key is unchanged and whose
outputs still match their checksums; a changed config section or input file recomputes
that stage and everything downstream, and an output changed since it was written
(overwritten, truncated, deleted) recomputes the stage with a warning naming the file.
A failed attempt's ``.partial`` directory is removed; one left by a killed run is
discarded by the next run before it recomputes that stage — finished stages are never lost.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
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
    external: list[Path] = field(default_factory=list)  # outputs written outside ``out`` (see add_output)

    @property
    def progress(self) -> bool:
        return bool(self.cfg.get("progress", True))

    def add_output(self, path: Path) -> None:
        """Record a file or directory the stage wrote outside its own directory (e.g. ``export_dir``):
        its checksums go into ``stage.json`` and are verified before the stage is reused."""
        self.external.append(Path(path).resolve())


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


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's contents (the exports' checksum)."""
    from fabric_jax.artifacts.export import sha256_file

    return sha256_file(path)


def _strings(x) -> Iterator[str]:
    if isinstance(x, str):
        yield x
    elif isinstance(x, dict):
        for v in x.values():
            yield from _strings(v)
    elif isinstance(x, (list, tuple)):
        for v in x:
            yield from _strings(v)


def input_files(config: dict) -> dict[str, str]:
    """{path: sha256} of every string in the config sections that names an existing file (its contents
    are part of the stage key: new data behind the same path recomputes)."""
    out = {}
    for s in _strings(config):
        try:
            if s and os.path.isfile(s):
                out[s] = file_sha256(Path(s))
        except (OSError, ValueError):  # unreadable: the stage itself reports it
            continue
    return out


def stage_key(cfg: DictConfig, stage: Stage, upstream_keys: dict[str, str]) -> tuple[str, dict]:
    """Hash of the stage's config sections, the contents of the files they name and the upstream identities."""
    record = {
        "stage": stage.name,
        "config": {s: _section(cfg, s) for s in stage.sections},
        "upstream": {u: upstream_keys[u] for u in stage.upstream},
    }
    files = input_files(record["config"])
    if files:
        record["input_files"] = files
    blob = json.dumps(record, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16], record


def output_checksums(out: Path, external: list[Path] = ()) -> dict[str, dict]:
    """{path: {bytes, sha256}} of every file a stage wrote (``stage.json`` excluded): relative to ``out``,
    absolute for the files under ``external`` paths (``StageContext.add_output``)."""
    res = {}
    for f in sorted(out.rglob("*")):
        if f.is_file() and not f.is_symlink() and f.relative_to(out).as_posix() != STAGE_RECORD:
            res[f.relative_to(out).as_posix()] = {"bytes": f.stat().st_size, "sha256": file_sha256(f)}
    for root in external:
        for f in sorted([root] if root.is_file() else root.rglob("*")):
            if f.is_file() and not f.is_symlink():
                res[str(f)] = {"bytes": f.stat().st_size, "sha256": file_sha256(f)}
    return res


def verify_outputs(out: Path, record: dict) -> str | None:
    """Why the stage's outputs differ from those recorded in ``stage.json`` (None if they match)."""
    outputs = record.get("outputs")
    if not isinstance(outputs, dict):
        return "stage.json has no output checksums"
    for rel, info in outputs.items():
        f = out / rel
        try:
            if not f.is_file():
                return f"{f} is missing"
            size = f.stat().st_size
            if size != info.get("bytes"):
                return f"{f} has {size} bytes, stage.json recorded {info.get('bytes')}"
            if file_sha256(f) != info.get("sha256"):
                return f"{f} does not match its checksum in stage.json"
        except (OSError, AttributeError) as e:
            return f"{f} cannot be checked ({e})"
    return None


def _identity(key: str, outputs: dict) -> str:
    """What downstream stages key on: the stage's key and the checksums of what it wrote."""
    blob = json.dumps({"key": key, "outputs": outputs}, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _read_record(path: Path) -> dict | None:
    try:
        return json.loads((path / STAGE_RECORD).read_text())
    except (OSError, ValueError):
        return None


def _discard(path: Path) -> None:
    if path.exists():
        shutil.rmtree(path, ignore_errors=True)


def run_stage(name: str, cfg: DictConfig, run_dir: Path, _keys: dict[str, str] | None = None) -> dict[str, str]:
    """Ensure ``name`` and everything upstream is finished and current; return {stage: identity}
    (a hash of the stage's key and its output checksums: what downstream keys depend on)."""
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
    reason = "new" if old is None else "config or input files changed"
    if old is not None and old.get("key") == key and old.get("complete"):
        bad = verify_outputs(out, old)
        if bad is None:
            log.info("stage %-12s reused (key %s)", name, key)
            keys[name] = _identity(key, old["outputs"])
            return keys
        log.warning("stage %s: output changed since it was written: %s; recomputing", name, bad)
        reason = "outputs changed"
    for stale in run_dir.glob(f".{name}.partial-*"):
        log.info("stage %-12s discarding interrupted attempt %s", name, stale.name)
        _discard(stale)
    tmp = run_dir / f".{name}.partial-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    ctx = StageContext(cfg=cfg, out=tmp, inputs={u: run_dir / u for u in stage.upstream}, run_dir=run_dir)
    log.info("stage %-12s computing (%s, key %s)", name, reason, key)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        summary = stage.compute(ctx) or {}
        outputs = output_checksums(tmp, ctx.external)
        record.update(key=key, complete=True, seconds=round(time.perf_counter() - t0, 3),
                      cpu_seconds=round(time.process_time() - c0, 3),
                      finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"), summary=summary, outputs=outputs)
        (tmp / STAGE_RECORD).write_text(json.dumps(record, indent=2, sort_keys=True, default=str))
    except BaseException:  # a failed attempt leaves nothing behind (a killed one: see above)
        _discard(tmp)
        raise
    trash = run_dir / f".{name}.old-{uuid.uuid4().hex[:8]}"
    if out.exists():
        os.replace(out, trash)
    os.replace(tmp, out)
    _discard(trash)
    log.info("stage %-12s done in %.1f s (%.1f s CPU)", name, record["seconds"], record["cpu_seconds"])
    keys[name] = _identity(key, outputs)
    return keys


def stage_summary(run_dir: Path, name: str) -> dict:
    rec = _read_record(run_dir / name)
    return {} if rec is None else rec.get("summary", {})


def stage_seconds(run_dir: Path, name: str, field: str = "seconds") -> float | None:
    """Wall seconds the stage's recorded computation took (``field="cpu_seconds"``: the process's CPU
    seconds, all threads; on a shared machine the steadier figure); None if it has no such record."""
    rec = _read_record(run_dir / name)
    return None if rec is None or rec.get(field) is None else float(rec[field])


@contextmanager
def user_errors(prog: str = "fabric-train"):
    """Bad input (config, files) ends the run with its message on stderr and exit status 2, not a traceback
    (``HYDRA_FULL_ERROR=1`` re-raises, with the traceback)."""
    try:
        yield
    except (ValueError, OSError, KeyError, MemoryError) as e:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        msg = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
        log.error("%s", msg)
        print(f"{prog}: error: {msg}\n(set HYDRA_FULL_ERROR=1 for the traceback)", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
