"""A disk cache of traced programs (``jax.export``): a warm process skips tracing and lowering.

``jax.jit`` keeps its traced programs per process and XLA's persistent compilation cache
(``jax_compilation_cache_dir``) saves only the backend compile: every new process still traces the Python
function and lowers it to StableHLO before that cache can be asked (on the 2-core CPU several seconds of the
default run). ``jit(fun, static_argnames=...)`` is ``jax.jit`` plus, while a directory is configured
(``configure``), a disk cache of the function exported with ``jax.export`` (StableHLO with its argument types)
for the flattened arguments, keyed by

- the function (module and qualified name) and a hash of the code and data of the ``fabric_jax`` package
  (``package_hash``: any change to any of its files invalidates every entry),
- jax / jaxlib versions, the backend and device kind, ``XLA_FLAGS`` and ``jax_enable_x64``,
- the pytree structure, shapes, dtypes and weak types of the array arguments and the values of the static
  arguments (a static value this module cannot write down exactly, e.g. a function, bypasses the cache for
  that call: it runs through ``jax.jit`` as usual).

A hit calls the deserialized program under ``jax.jit`` (its compile is the persistent compilation cache's as
before); a miss exports, calls the export the same way (one program whichever it was) and writes the entry.
An entry is one file: a header (magic, SHA-256 of the payload) and the pickled payload (the key's full text,
the serialized export, the output pytree definition). A file whose header, checksum, key text or argument
types do not match is ignored with a warning and the program traced again (and the file rewritten), so a stale
or corrupt entry costs a trace, never a wrong result. Files are written atomically (temporary name, rename).
Off by default (``configure(None)``); several devices, a call inside another trace or a program that
``jax.export`` refuses (a warning) run as plain ``jax.jit``. The entries
are pickles: the directory is trusted as the compilation cache is (keep it private).
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import logging
import os
import pickle
import threading
from dataclasses import fields, is_dataclass
from enum import Enum
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from fabric_jax.fileio import atomic_write_bytes

__all__ = ["jit", "configure", "directory", "package_hash", "stats", "CacheError"]

log = logging.getLogger("fabric_jax.jitcache")

MAGIC = b"FJXEXEC1"
_state: dict[str, Any] = {"dir": None}
_lock = threading.Lock()
_stats = {"hits": 0, "misses": 0, "bypass": 0, "rejected": 0}


class CacheError(ValueError):
    """An entry that cannot be used (bad header, checksum, key or contents); the caller recompiles."""


class _Unkeyable(Exception):
    """A static argument whose value cannot be written down exactly: the call bypasses the cache."""


def configure(path: str | os.PathLike | None) -> None:
    """Cache traced programs under ``path`` (created if missing); None: off (every call is plain ``jax.jit``)."""
    if path is None or str(path) == "":
        _state["dir"] = None
        return
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    _state["dir"] = p


def directory() -> Path | None:
    """The configured cache directory (None: off)."""
    return _state["dir"]


def stats() -> dict[str, int]:
    """Counts since start: hits (read from disk), misses (traced and written), bypasses, rejected files."""
    return dict(_stats)


@functools.lru_cache(maxsize=1)
def package_hash() -> str:
    """SHA-256 over the relative path and bytes of every file of the ``fabric_jax`` package (sources and data,
    ``__pycache__`` excluded): the code version every entry is keyed on."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*")):
        if f.is_file() and "__pycache__" not in f.parts and f.suffix not in (".pyc", ".pyo"):
            h.update(f.relative_to(root).as_posix().encode() + b"\0")
            h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()


def _token(x: Any) -> Any:
    """An exact, process-independent description of a static argument (nested tuples of plain values)."""
    if x is None or isinstance(x, (bool, int, str, bytes)):
        return (type(x).__name__, x)
    if isinstance(x, float):
        return ("float", float.hex(x))
    if isinstance(x, Enum):
        return ("enum", type(x).__module__, type(x).__qualname__, x.name)
    if isinstance(x, np.generic):
        return ("np", str(x.dtype), x.tobytes())
    if isinstance(x, np.ndarray):
        return ("ndarray", str(x.dtype), x.shape, hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest())
    if is_dataclass(x) and not isinstance(x, type):
        return ("dc", type(x).__module__, type(x).__qualname__,
                tuple((f.name, _token(getattr(x, f.name))) for f in fields(x)))
    if isinstance(x, tuple) and hasattr(x, "_fields"):
        return ("nt", type(x).__module__, type(x).__qualname__, tuple(_token(v) for v in x))
    if isinstance(x, (tuple, list, frozenset, set)):
        items = [_token(v) for v in x]
        if isinstance(x, (frozenset, set)):
            items = sorted(items, key=repr)
        return (type(x).__name__, tuple(items))
    if isinstance(x, dict):
        return ("dict", tuple(sorted(((_token(k), _token(v)) for k, v in x.items()), key=repr)))
    raise _Unkeyable(f"{type(x).__module__}.{type(x).__qualname__}")


def _env_token() -> tuple:
    import jaxlib

    dev = jax.devices()[0]
    return (jax.__version__, jaxlib.__version__, dev.platform, str(getattr(dev, "device_kind", "")),
            os.environ.get("XLA_FLAGS", ""), bool(jax.config.jax_enable_x64), package_hash())


def _leaf_token(x: Any) -> str:
    if isinstance(x, jax.core.Tracer):
        raise _Unkeyable("tracer")
    if isinstance(x, jax.Array) and len(x.sharding.device_set) != 1:
        raise _Unkeyable("sharded array")
    return str(jax.typeof(x))


def _write(path: Path, payload: bytes) -> None:
    atomic_write_bytes(path, MAGIC + hashlib.sha256(payload).digest() + payload)


def read_entry(path: Path, key_text: str) -> tuple[bytes, Any]:
    """(serialized ``jax.export`` program, output pytree definition) of the entry at ``path`` for ``key_text``;
    ``CacheError`` naming the file and what is wrong when it is not a valid entry for that key."""
    blob = Path(path).read_bytes()
    n = len(MAGIC) + 32
    if len(blob) < n or blob[:len(MAGIC)] != MAGIC:
        raise CacheError(f"{path}: not a fabric_jax program cache entry (bad header)")
    payload = blob[n:]
    if hashlib.sha256(payload).digest() != blob[len(MAGIC):n]:
        raise CacheError(f"{path}: checksum mismatch (truncated or corrupt)")
    try:
        doc = pickle.loads(payload)
        stored_key, program, out_tree = doc["key"], doc["program"], doc["out_tree"]
    except Exception as e:  # noqa: BLE001  (any unpickling failure is a bad entry)
        raise CacheError(f"{path}: unreadable contents ({type(e).__name__}: {e})") from None
    if stored_key != key_text:
        raise CacheError(f"{path}: written for another key")
    return program, out_tree


class CachedJit:
    """``jax.jit(fun, static_argnames=...)`` with the disk cache of traced programs (see the module doc)."""

    def __init__(self, fun: Callable, static_argnames: tuple[str, ...] = (), **jit_kwargs):
        self._fun = fun
        self._name = f"{getattr(fun, '__module__', '?')}.{getattr(fun, '__qualname__', repr(fun))}"
        self._static = tuple(static_argnames)
        self._jit_kw = dict(jit_kwargs)
        self._jit = jax.jit(fun, static_argnames=self._static or None, **jit_kwargs)
        self._kw_token = repr(sorted((k, repr(v)) for k, v in jit_kwargs.items()))
        try:
            sig = inspect.signature(fun)
            ok = all(p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) for p in sig.parameters.values())
        except (TypeError, ValueError):
            sig, ok = None, False
        self._sig = sig if ok else None
        self._params = tuple(sig.parameters) if ok else ()
        self._mem: dict[str, tuple] = {}
        functools.update_wrapper(self, fun)

    def lower(self, *args, **kwargs):
        """``jax.jit(fun).lower`` (uncached)."""
        return self._jit.lower(*args, **kwargs)

    def __call__(self, *args, **kwargs):
        if _state["dir"] is None or self._sig is None:
            return self._jit(*args, **kwargs)
        try:
            bound = self._sig.bind(*args, **kwargs)
            bound.apply_defaults()
            dyn = tuple(v for k, v in bound.arguments.items() if k not in self._static)
            static = {k: v for k, v in bound.arguments.items() if k in self._static}
            leaves, tree = jax.tree_util.tree_flatten((dyn, {}))
            if jax.device_count() != 1:
                raise _Unkeyable("several devices")
            key_text = repr((self._name, self._kw_token, _env_token(), str(tree),
                             tuple(_leaf_token(x) for x in leaves),
                             tuple((k, _token(v)) for k, v in sorted(static.items()))))
        except _Unkeyable as e:
            _stats["bypass"] += 1
            log.debug("jitcache: %s bypassed (%s)", self._name, e)
            return self._jit(*args, **kwargs)
        entry = self._mem.get(key_text)
        if entry is None:
            try:
                entry = self._load_or_compile(key_text, dyn, static, leaves, tree)
            except Exception as e:  # noqa: BLE001  (a program jax.export cannot take runs as plain jax.jit)
                log.warning("jitcache: %s not cached (export failed: %s: %s); plain jax.jit", self._name,
                            type(e).__name__, e)
                entry = self._mem[key_text] = (None, None)
        call, out_tree = entry
        if call is None:
            _stats["bypass"] += 1
            return self._jit(*args, **kwargs)
        return jax.tree_util.tree_unflatten(out_tree, call(*leaves))

    def _load_or_compile(self, key_text: str, dyn: list, static: dict, leaves: list, tree) -> tuple:
        """(jitted call of the exported program, output pytree) for ``key_text``: from its file, else traced,
        exported and written."""
        from jax import export

        digest = hashlib.sha256(key_text.encode()).hexdigest()[:40]
        short = self._name.rsplit(".", 1)[-1].strip("<>_") or "fn"
        path = _state["dir"] / f"{short}-{digest}.jexp"
        avals = [jax.typeof(x) for x in leaves]
        exp = out_tree = None
        if path.is_file():
            try:
                blob, out_tree = read_entry(path, key_text)
                try:
                    exp = export.deserialize(bytearray(blob))
                except Exception as e:  # noqa: BLE001  (any failure to read the program is a bad entry)
                    raise CacheError(f"{path}: unreadable program ({type(e).__name__}: {e})") from None
                if [(a.shape, a.dtype) for a in exp.in_avals] != [(a.shape, a.dtype) for a in avals]:
                    raise CacheError(f"{path}: written for other argument shapes")
                _stats["hits"] += 1
            except CacheError as e:
                _stats["rejected"] += 1
                log.warning("jitcache: ignoring %s and recomputing: %s", path, e)
                exp = None
        if exp is None:
            names = [k for k in self._params if k not in self._static]
            holder = {}

            def flat(*xs):
                args, _ = jax.tree_util.tree_unflatten(tree, xs)
                out = self._fun(**dict(zip(names, args)), **static)
                out_leaves, holder["tree"] = jax.tree_util.tree_flatten(out)
                return out_leaves

            specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in avals]
            exp = export.export(jax.jit(flat))(*specs)
            out_tree = holder["tree"]
            _stats["misses"] += 1
            try:
                _write(path, pickle.dumps({"key": key_text, "program": bytes(exp.serialize()), "out_tree": out_tree},
                                          protocol=pickle.HIGHEST_PROTOCOL))
            except (OSError, ImportError, pickle.PicklingError, TypeError, ValueError) as e:  # flatbuffers missing
                log.warning("jitcache: %s not written (%s)", path, e)
        entry = (jax.jit(exp.call, **self._jit_kw), out_tree)
        with _lock:
            self._mem[key_text] = entry
        return entry


def jit(fun: Callable | None = None, *, static_argnames: tuple[str, ...] | str = (), **jit_kwargs):
    """``jax.jit`` with the disk cache of compiled programs; also a decorator (``@jit(static_argnames=...)``).
    Static arguments by name only (``static_argnames``)."""
    if isinstance(static_argnames, str):
        static_argnames = (static_argnames,)
    if fun is None:
        return lambda f: CachedJit(f, tuple(static_argnames), **jit_kwargs)
    return CachedJit(fun, tuple(static_argnames), **jit_kwargs)
