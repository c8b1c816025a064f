"""Versioned, checksummed export directories: what the pipeline hands to the runtime.

Layout of an export directory (schema version ``SCHEMA_VERSION``)::

    manifest.json   schema_version, package, package_version, created (UTC ISO-8601),
                    config (the full resolved config), files {name: {sha256, bytes}},
                    manifest_sha256 (``manifest_digest``: the SHA-256 of the rest, canonical JSON)
    library.json    entries [{name, model: {name, states, actions, observations},
                    policy: {action_names, n_vectors}}]
    models.npz      "<i>.T" (A,S,S) "<i>.O" (A,S,Z) "<i>.R" (A,S,S) "<i>.gamma" () "<i>.b0" (S,)
    policies.npz    "<i>.alphas" (K,S) "<i>.actions" (K,) "<i>.valid" (K,) "<i>.lower" ()
                    "<i>.upper" () "<i>.iterations" () "<i>.converged" ()
    abps.json       type_names, policy_names, scalars/strings of the ABPS dict, arrays {name: {shape, dtype}}
    abps.npz        mu (n_types, n_policies), sigma (n_types, n_policies),
                    obs_log_probs (n_policies, n_types, n_codes), any further arrays
    coding.json     (optional) observables [n names], class_of_code [2**n] (the POMDP
                    observation index of each raw vector), abps_code_of_code [2**n]
                    (the ABPS observation code of each raw vector)

Raw observation vectors index the coding tables little-endian: ``code = sum(bit_i << i)``
with bit i the i-th name of ``observables`` (``pack_bits``). The tables are built by the
exporter from whatever encoding the models use (``coding_tables``), so the runtime needs
no model code.

Writing is atomic: everything goes to a temporary sibling directory, is fsynced, then
renamed into place; a failure leaves no partial directory. Loading checks the schema
version, the manifest's own checksum, every file's size and SHA-256, bounds what each
``.npz`` unpacks to before decompressing it, then every field's shape and values, and
raises ``ArtifactError`` naming the file and field at the first mismatch.

This module uses numpy, json and hashlib only; ``load_artifacts(..., as_pytrees=True)``
imports JAX (to build ``POMDP``/``Policy`` pytrees) only when asked.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import io
import json
import math
import os
import shutil
import tempfile
import zipfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fabric_jax.fileio import atomic_write_bytes, fsync_dir

__all__ = [
    "SCHEMA_VERSION",
    "ArtifactError",
    "Artifacts",
    "ModelTables",
    "PolicyTables",
    "Coding",
    "export_artifacts",
    "load_artifacts",
    "coding_tables",
    "pack_bits",
    "sha256_file",
    "atomic_write_bytes",
    "manifest_digest",
]

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
SELF_DIGEST = "manifest_sha256"  # the manifest's checksum of its own content (config, file list, ...)
NPZ_MAX_RATIO = 16  # an archive may hold at most this many times its size (or its size + NPZ_SLACK) unpacked
NPZ_SLACK = 64 << 20
_REQUIRED_ABPS = ("mu", "sigma", "obs_log_probs")
_STOCH_ATOL = 1e-4


class ArtifactError(ValueError):
    """An export (or a state file) does not match what this version reads.

    ``file`` and ``field`` name where; the message says what was found and what was expected.
    """

    def __init__(self, file: str, field: str, message: str):
        self.file = file
        self.field = field
        super().__init__(f"{file}: field {field}: {message}")


# --------------------------------------------------------------------------- plain containers


@dataclasses.dataclass(frozen=True)
class ModelTables:
    """A POMDP as numpy arrays (float64): T (A,S,S), O (A,S,Z), R (A,S,S), gamma (), b0 (S,)."""

    T: np.ndarray
    O: np.ndarray
    R: np.ndarray
    gamma: np.ndarray
    b0: np.ndarray
    states: tuple[str, ...] = ()
    actions: tuple[str, ...] = ()
    observations: tuple[str, ...] = ()
    name: str = ""

    @property
    def n_states(self) -> int:
        return int(self.T.shape[-1])

    @property
    def n_actions(self) -> int:
        return int(self.T.shape[0])

    @property
    def n_obs(self) -> int:
        return int(self.O.shape[-1])


@dataclasses.dataclass(frozen=True)
class PolicyTables:
    """An alpha-vector policy as numpy arrays: alphas (K,S), actions (K,) int, valid (K,) bool, bounds ()."""

    alphas: np.ndarray
    actions: np.ndarray
    valid: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    action_names: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class Coding:
    """Raw observation vector -> POMDP observation index / ABPS code, as lookup tables of length 2**n."""

    observables: tuple[str, ...]
    class_of_code: np.ndarray
    abps_code_of_code: np.ndarray


@dataclasses.dataclass(frozen=True)
class Artifacts:
    """A loaded export. ``models``/``policies`` are ``POMDP``/``Policy`` if loaded with ``as_pytrees``."""

    path: Path
    manifest: dict
    names: tuple[str, ...]
    models: tuple
    policies: tuple
    abps: dict  # arrays (np.ndarray) and scalars/strings from abps.json
    type_names: tuple[str, ...]
    policy_names: tuple[str, ...]
    coding: Coding | None

    @property
    def config(self) -> dict:
        return self.manifest["config"]


# --------------------------------------------------------------------------- helpers


def pack_bits(bits) -> int:
    """Little-endian code of a boolean vector: sum(bit_i << i)."""
    return int(sum(1 << i for i, b in enumerate(bits) if b))


def coding_tables(observables: Sequence[str], to_class: Callable, to_abps_code: Callable | None = None) -> dict:
    """Enumerate all 2**n raw vectors and tabulate ``to_class(vec)`` (and ``to_abps_code(vec)``).

    ``vec`` is a numpy bool array of length n in the order of ``observables``. Returns the
    ``coding`` dict that ``export_artifacts`` takes.
    """
    n = len(observables)
    vecs = ((np.arange(2**n)[:, None] >> np.arange(n)[None, :]) & 1).astype(bool)
    cls = np.array([int(to_class(v)) for v in vecs], dtype=np.int32)
    abps = np.array([int((to_abps_code or to_class)(v)) for v in vecs], dtype=np.int32)
    return {"observables": list(observables), "class_of_code": cls, "abps_code_of_code": abps}


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file's contents, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def manifest_digest(manifest: Mapping) -> str:
    """SHA-256 of a manifest's canonical JSON (sorted keys, no spaces), its own ``manifest_sha256`` left out:
    stored in the manifest, it detects any change to the config or the file list."""
    body = {k: v for k, v in manifest.items() if k != SELF_DIGEST}
    blob = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()


def _fsync_write(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return buf.getvalue()


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=1, sort_keys=False, allow_nan=False) + "\n").encode()


def _jsonable(x):
    """Config values -> JSON (numpy scalars/arrays to Python, tuples to lists)."""
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"config value {x!r} of type {type(x).__name__} is not JSON-serialisable")


# --------------------------------------------------------------------------- export


def export_artifacts(
    out_dir: str | os.PathLike,
    *,
    library: Sequence[tuple[str, Any, Any]],
    abps: Mapping[str, Any],
    config: Mapping[str, Any],
    coding: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write an export directory atomically and return its path.

    library: [(name, POMDP-like, Policy-like)] (anything with the POMDP/Policy fields);
    abps: {"mu": (n_types, n_policies), "sigma": same, "obs_log_probs": (n_policies, n_types,
    n_codes), "type_names": [n_types], "policy_names": [n_policies] (default: the library's
    names, which they must equal), further arrays or JSON scalars/strings};
    config: the full resolved config (JSON-serialisable); coding: see ``coding_tables``.
    The export is checked by ``load_artifacts`` before it is moved into place.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir}: export directory exists (pass overwrite=True to replace it)")
    from fabric_jax import __version__

    files: dict[str, bytes] = {}
    entries, models, pols = [], {}, {}
    if not library:
        raise ValueError("export_artifacts: the library is empty")
    for i, (name, model, policy) in enumerate(library):
        for f in ("T", "O", "R", "gamma", "b0"):
            models[f"{i}.{f}"] = np.asarray(getattr(model, f), dtype=np.float64)
        for f in ("alphas", "lower", "upper"):
            pols[f"{i}.{f}"] = np.asarray(getattr(policy, f), dtype=np.float64)
        pols[f"{i}.actions"] = np.asarray(policy.actions, dtype=np.int32)
        pols[f"{i}.valid"] = np.asarray(policy.valid, dtype=bool)
        pols[f"{i}.iterations"] = np.asarray(policy.iterations, dtype=np.int32)
        pols[f"{i}.converged"] = np.asarray(policy.converged, dtype=bool)
        entries.append({
            "name": str(name),
            "model": {
                "name": str(getattr(model, "name", "")),
                "states": list(getattr(model, "states", ())),
                "actions": list(getattr(model, "actions", ())),
                "observations": list(getattr(model, "observations", ())),
            },
            "policy": {
                "action_names": list(getattr(policy, "action_names", ())),
                "n_vectors": int(np.shape(policy.alphas)[0]) if np.ndim(policy.alphas) == 2 else -1,
            },
        })
    names = [e["name"] for e in entries]
    files["library.json"] = _json_bytes({"entries": entries})
    files["models.npz"] = _npz_bytes(models)
    files["policies.npz"] = _npz_bytes(pols)

    abps = dict(abps)
    missing = [k for k in _REQUIRED_ABPS + ("type_names",) if k not in abps]
    if missing:
        raise ValueError(f"export_artifacts: abps lacks {missing}")
    meta = {"type_names": [str(t) for t in abps.pop("type_names")],
            "policy_names": [str(p) for p in abps.pop("policy_names", names)]}
    arrays = {}
    for k, v in abps.items():
        if isinstance(v, (str, bool, int, float)) or v is None:
            meta[k] = _jsonable(v)
        else:
            arr = np.asarray(v)
            if arr.dtype == object or arr.dtype.kind in "USO":
                meta[k] = _jsonable(arr.tolist())
            else:
                arrays[k] = arr
    meta["arrays"] = {k: {"shape": list(a.shape), "dtype": str(a.dtype)} for k, a in arrays.items()}
    files["abps.json"] = _json_bytes(meta)
    files["abps.npz"] = _npz_bytes(arrays)

    if coding is not None:
        files["coding.json"] = _json_bytes({
            "observables": [str(o) for o in coding["observables"]],
            "class_of_code": np.asarray(coding["class_of_code"]).astype(int).tolist(),
            "abps_code_of_code": np.asarray(coding.get("abps_code_of_code", coding["class_of_code"])).astype(int).tolist(),
        })

    manifest = {
        "schema_version": SCHEMA_VERSION,
        "package": "fabric_jax",
        "package_version": __version__,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "config": _jsonable(dict(config)),
        "files": {n: {"sha256": hashlib.sha256(b).hexdigest(), "bytes": len(b)} for n, b in files.items()},
    }
    manifest[SELF_DIGEST] = manifest_digest(manifest)
    files[MANIFEST] = _json_bytes(manifest)

    parent = out_dir.parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=parent))
    try:
        for n, b in files.items():
            _fsync_write(tmp / n, b)
        fsync_dir(tmp)
        load_artifacts(tmp)  # refuse to publish what we could not read back
        if out_dir.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=parent))
            os.rmdir(old)
            os.replace(out_dir, old)
            os.replace(tmp, out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out_dir)
        fsync_dir(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


# --------------------------------------------------------------------------- load


def _read_json(path: Path, name: str):
    try:
        return json.loads((path / name).read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtifactError(name, "<json>", f"not valid JSON ({e})") from None


def _check_npz_sizes(f: Path, name: str) -> None:
    """Bound what an .npz unpacks to before anything is decompressed: every member a ``.npy`` whose header's
    shape and dtype agree with the member's stated size, and all members together at most
    ``NPZ_MAX_RATIO`` times the archive's size (or its size + ``NPZ_SLACK``): no zip bomb is inflated."""
    size = f.stat().st_size
    limit = max(NPZ_MAX_RATIO * size, size + NPZ_SLACK)
    with zipfile.ZipFile(f) as zf:
        infos = zf.infolist()
        total = sum(i.file_size for i in infos)
        if total > limit:
            raise ArtifactError(name, "<npz>", f"unpacks to {total} bytes, more than {limit} allowed for a "
                                              f"{size}-byte archive (a zip bomb or not an export)")
        for info in infos:
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            with zf.open(info) as m:
                try:
                    version = np.lib.format.read_magic(m)
                    read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)
                    shape, _fortran, dtype = read_header(m)
                except (ValueError, OSError, EOFError) as e:
                    raise ArtifactError(name, key, f"not a .npy array ({e})") from None
            need = int(np.prod(shape, dtype=object)) * dtype.itemsize
            if dtype.hasobject or need > info.file_size:
                raise ArtifactError(name, key, f"header declares shape {shape} dtype {dtype} ({need} bytes), "
                                               f"the member holds {info.file_size} bytes")


def _read_npz(path: Path, name: str) -> dict[str, np.ndarray]:
    try:
        _check_npz_sizes(path / name, name)
        with np.load(path / name, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, OSError, EOFError, NotImplementedError) as e:
        if isinstance(e, ArtifactError):
            raise
        raise ArtifactError(name, "<npz>", f"not a readable .npz archive ({e})") from None


def _need(obj: Mapping, key: str, file: str, kind, where: str = "") -> Any:
    field = f"{where}{key}"
    if not isinstance(obj, Mapping) or key not in obj:
        raise ArtifactError(file, field, "missing")
    v = obj[key]
    if kind is not None and not isinstance(v, kind):
        raise ArtifactError(file, field, f"is {type(v).__name__} {v!r:.60}, expected {getattr(kind, '__name__', kind)}")
    return v


def _names(v, file, field) -> tuple[str, ...]:
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise ArtifactError(file, field, f"expected a list of strings, got {v!r:.80}")
    return tuple(v)


def _arr(z: Mapping[str, np.ndarray], key: str, file: str, shape=None, kind="f") -> np.ndarray:
    if key not in z:
        raise ArtifactError(file, key, "missing")
    a = z[key]
    if kind == "f":
        if a.dtype.kind not in "fiu":
            raise ArtifactError(file, key, f"dtype {a.dtype}, expected a number type")
        a = a.astype(np.float64)
        if not np.all(np.isfinite(a)):
            bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
            raise ArtifactError(file, key, f"non-finite entry {a[bad]} at index {bad}")
    elif kind == "i":
        if a.dtype.kind not in "iu":
            raise ArtifactError(file, key, f"dtype {a.dtype}, expected an integer type")
        a = a.astype(np.int64)
    elif kind == "b":
        if a.dtype != bool:
            raise ArtifactError(file, key, f"dtype {a.dtype}, expected bool")
    if shape is not None:
        if len(shape) != a.ndim or any(s is not None and s != d for s, d in zip(shape, a.shape)):
            want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
            raise ArtifactError(file, key, f"shape {a.shape}, expected {want}")
    return a


def _stochastic(a: np.ndarray, file: str, key: str) -> None:
    if np.any(a < 0):
        bad = tuple(int(i) for i in np.argwhere(a < 0)[0])
        raise ArtifactError(file, key, f"negative probability {a[bad]:g} at index {bad}")
    s = a.sum(-1)
    if np.any(np.abs(s - 1.0) > _STOCH_ATOL):
        bad = tuple(int(i) for i in np.argwhere(np.abs(s - 1.0) > _STOCH_ATOL)[0])
        raise ArtifactError(file, key, f"row {bad} sums to {s[bad]:.9g}, expected 1")


def _check_manifest(path: Path) -> dict:
    if not path.is_dir():
        raise ArtifactError(str(path), "<directory>", "export directory not found")
    if not (path / MANIFEST).is_file():
        raise ArtifactError(MANIFEST, "<file>", f"missing from {path}")
    m = _read_json(path, MANIFEST)
    if not isinstance(m, dict):
        raise ArtifactError(MANIFEST, "<json>", "expected a JSON object")
    v = _need(m, "schema_version", MANIFEST, None)
    if v != SCHEMA_VERSION or isinstance(v, bool):
        raise ArtifactError(MANIFEST, "schema_version", f"is {v!r}, this fabric_jax reads schema version {SCHEMA_VERSION}")
    pkg = _need(m, "package", MANIFEST, str)
    if pkg != "fabric_jax":
        raise ArtifactError(MANIFEST, "package", f"is {pkg!r}, expected 'fabric_jax'")
    _need(m, "package_version", MANIFEST, str)
    _need(m, "created", MANIFEST, str)
    _need(m, "config", MANIFEST, dict)
    files = _need(m, "files", MANIFEST, dict)
    own = _need(m, SELF_DIGEST, MANIFEST, str)
    if own != manifest_digest(m):
        raise ArtifactError(MANIFEST, SELF_DIGEST, "the manifest's content (config, file list) does not match its "
                                                   "own checksum: altered after export")
    for req in ("library.json", "models.npz", "policies.npz", "abps.json", "abps.npz"):
        if req not in files:
            raise ArtifactError(MANIFEST, f"files.{req}", "missing (every export lists it)")
    for name, info in files.items():
        where = f"files.{name}."
        digest = _need(info, "sha256", MANIFEST, str, where)
        size = _need(info, "bytes", MANIFEST, int, where)
        if "/" in name or "\\" in name or name.startswith("."):
            raise ArtifactError(MANIFEST, f"files.{name}", "not a plain file name")
        f = path / name
        if not f.is_file():
            raise ArtifactError(name, "<file>", f"listed in {MANIFEST} but missing from {path}")
        actual = f.stat().st_size
        if actual != size:
            raise ArtifactError(name, "bytes", f"file has {actual} bytes, {MANIFEST} says {size} (truncated or altered)")
        got = sha256_file(f)
        if got != digest:
            raise ArtifactError(name, "sha256", f"checksum {got[:16]}… does not match {MANIFEST}'s {digest[:16]}…")
    return m


def load_artifacts(path: str | os.PathLike, *, as_pytrees: bool = False) -> Artifacts:
    """Load and verify an export directory.

    Returns ``Artifacts`` with numpy ``ModelTables``/``PolicyTables`` (default; no JAX import)
    or, with ``as_pytrees=True``, ``fabric_jax.models.pomdp.POMDP`` and
    ``fabric_jax.solvers.policy.Policy`` pytrees. Raises ``ArtifactError``.
    """
    path = Path(path)
    manifest = _check_manifest(path)

    lib = _read_json(path, "library.json")
    entries = _need(lib, "entries", "library.json", list)
    if not entries:
        raise ArtifactError("library.json", "entries", "empty library")
    mz = _read_npz(path, "models.npz")
    pz = _read_npz(path, "policies.npz")
    names, models, policies = [], [], []
    for i, e in enumerate(entries):
        w = f"entries[{i}]."
        name = _need(e, "name", "library.json", str, w)
        m = _need(e, "model", "library.json", dict, w)
        p = _need(e, "policy", "library.json", dict, w)
        states = _names(_need(m, "states", "library.json", list, w + "model."), "library.json", w + "model.states")
        actions = _names(_need(m, "actions", "library.json", list, w + "model."), "library.json", w + "model.actions")
        obsn = _names(_need(m, "observations", "library.json", list, w + "model."), "library.json", w + "model.observations")
        mname = _need(m, "name", "library.json", str, w + "model.")
        anames = _names(_need(p, "action_names", "library.json", list, w + "policy."), "library.json", w + "policy.action_names")
        T = _arr(mz, f"{i}.T", "models.npz", (None, None, None))
        A, S, S2 = T.shape
        if S != S2:
            raise ArtifactError("models.npz", f"{i}.T", f"shape {T.shape}, expected (A, S, S)")
        O = _arr(mz, f"{i}.O", "models.npz", (A, S, None))
        Z = O.shape[2]
        R = _arr(mz, f"{i}.R", "models.npz", (A, S, S))
        gamma = _arr(mz, f"{i}.gamma", "models.npz", ())
        b0 = _arr(mz, f"{i}.b0", "models.npz", (S,))
        _stochastic(T, "models.npz", f"{i}.T")
        _stochastic(O, "models.npz", f"{i}.O")
        _stochastic(b0, "models.npz", f"{i}.b0")
        if not 0.0 < float(gamma) <= 1.0:
            raise ArtifactError("models.npz", f"{i}.gamma", f"is {float(gamma)}, expected in (0, 1]")
        for fld, nm, n in (("states", states, S), ("actions", actions, A), ("observations", obsn, Z)):
            if nm and len(nm) != n:
                raise ArtifactError("library.json", f"{w}model.{fld}", f"{len(nm)} names for {n} entries in models.npz")
        alphas = _arr(pz, f"{i}.alphas", "policies.npz", (None, S))
        K = alphas.shape[0]
        pa = _arr(pz, f"{i}.actions", "policies.npz", (K,), kind="i")
        valid = _arr(pz, f"{i}.valid", "policies.npz", (K,), kind="b")
        if not valid.any():
            raise ArtifactError("policies.npz", f"{i}.valid", "no valid alpha vector")
        if np.any((pa < 0) | (pa >= A)):
            bad = int(np.argwhere((pa < 0) | (pa >= A))[0, 0])
            raise ArtifactError("policies.npz", f"{i}.actions", f"action {pa[bad]} at slot {bad} outside [0, {A})")
        lower = _arr(pz, f"{i}.lower", "policies.npz", ())
        upper = _arr(pz, f"{i}.upper", "policies.npz", ())
        its = _arr(pz, f"{i}.iterations", "policies.npz", (), kind="i")
        conv = _arr(pz, f"{i}.converged", "policies.npz", (), kind="b")
        names.append(name)
        models.append(ModelTables(T, O, R, gamma, b0, states, actions, obsn, mname))
        policies.append(PolicyTables(alphas, pa.astype(np.int32), valid, lower, upper, its, conv, anames))
    if len(set(names)) != len(names):
        raise ArtifactError("library.json", "entries[].name", f"duplicate names {sorted({n for n in names if names.count(n) > 1})}")
    extra = sorted(set(mz) - {f"{i}.{f}" for i in range(len(entries)) for f in ("T", "O", "R", "gamma", "b0")})
    if extra:
        raise ArtifactError("models.npz", extra[0], f"not in library.json's {len(entries)} entries")

    meta = _read_json(path, "abps.json")
    if not isinstance(meta, dict):
        raise ArtifactError("abps.json", "<json>", "expected a JSON object")
    types = _names(_need(meta, "type_names", "abps.json", list), "abps.json", "type_names")
    pnames = _names(_need(meta, "policy_names", "abps.json", list), "abps.json", "policy_names")
    if len(set(types)) != len(types) or not types:
        raise ArtifactError("abps.json", "type_names", f"expected unique, non-empty names, got {list(types)}")
    if list(pnames) != names:
        raise ArtifactError("abps.json", "policy_names", f"{list(pnames)} do not equal library.json's names {names}")
    az = _read_npz(path, "abps.npz")
    declared = _need(meta, "arrays", "abps.json", dict)
    nT, nP = len(types), len(pnames)
    mu = _arr(az, "mu", "abps.npz", (nT, nP))
    sigma = _arr(az, "sigma", "abps.npz", (nT, nP))
    if np.any(sigma <= 0):
        raise ArtifactError("abps.npz", "sigma", f"non-positive entry {sigma.min():g} (expected > 0)")
    lp = az.get("obs_log_probs")
    if lp is None:
        raise ArtifactError("abps.npz", "obs_log_probs", "missing")
    if lp.dtype.kind != "f" or lp.shape[:2] != (nP, nT) or lp.ndim != 3:
        raise ArtifactError("abps.npz", "obs_log_probs", f"shape {lp.shape} dtype {lp.dtype}, expected float ({nP}, {nT}, n_codes)")
    lp = lp.astype(np.float64)
    if np.any(np.isnan(lp)) or np.any(lp > 1e-9) or np.any(lp == np.inf):
        raise ArtifactError("abps.npz", "obs_log_probs", "entries must be log-probabilities (<= 0, not NaN)")
    tot = np.logaddexp.reduce(lp, axis=-1)
    if np.any(np.abs(tot) > 1e-3):
        bad = tuple(int(i) for i in np.argwhere(np.abs(tot) > 1e-3)[0])
        raise ArtifactError("abps.npz", "obs_log_probs", f"distribution (policy, type)={bad} sums to {math.exp(tot[bad]):.6g}, expected 1")
    arrays = {}
    for k, a in az.items():
        if k not in declared:
            raise ArtifactError("abps.npz", k, "array not declared in abps.json 'arrays'")
        d = declared[k]
        if not isinstance(d, dict) or list(a.shape) != d.get("shape") or str(a.dtype) != d.get("dtype"):
            raise ArtifactError("abps.npz", k, f"shape {list(a.shape)} dtype {a.dtype} differ from abps.json's {d}")
        arrays[k] = a
    for k in declared:
        if k not in az:
            raise ArtifactError("abps.npz", k, "declared in abps.json but missing")
    arrays.update(mu=mu, sigma=sigma, obs_log_probs=lp)
    scalars = {k: v for k, v in meta.items() if k not in ("arrays", "type_names", "policy_names")}
    if "hazard" in scalars:
        h = scalars["hazard"]
        if not isinstance(h, (int, float)) or isinstance(h, bool) or not 0.0 <= h < 1.0:
            raise ArtifactError("abps.json", "hazard", f"is {h!r}, expected a number in [0, 1)")
    abps_all = {**scalars, **arrays}

    coding = None
    if "coding.json" in manifest["files"]:
        c = _read_json(path, "coding.json")
        obs = _names(_need(c, "observables", "coding.json", list), "coding.json", "observables")
        n = len(obs)
        tabs = []
        for fld, hi, what in (("class_of_code", None, "observation index"), ("abps_code_of_code", lp.shape[2], "ABPS code")):
            v = _need(c, fld, "coding.json", list)
            if len(v) != 2**n or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
                raise ArtifactError("coding.json", fld, f"expected {2**n} integers (2**{n} observables), got {len(v)} entries")
            arr = np.asarray(v, dtype=np.int64)
            lim = hi if hi is not None else min(m.n_obs for m in models)
            if arr.min() < 0 or arr.max() >= lim:
                raise ArtifactError("coding.json", fld, f"{what} values in [{arr.min()}, {arr.max()}], expected in [0, {lim})")
            tabs.append(arr)
        coding = Coding(obs, tabs[0], tabs[1])

    if as_pytrees:
        models, policies = _to_pytrees(models, policies)
    return Artifacts(path, manifest, tuple(names), tuple(models), tuple(policies), abps_all, types, pnames, coding)


def _to_pytrees(models, policies):
    from fabric_jax.models.pomdp import POMDP
    from fabric_jax.solvers.policy import Policy

    ms = [POMDP(m.T, m.O, m.R, m.gamma, m.b0, m.states, m.actions, m.observations, m.name) for m in models]
    ps = [Policy(p.alphas, p.actions, p.valid, p.lower, p.upper, p.iterations.astype(np.int32), p.converged, p.action_names)
          for p in policies]
    return ms, ps
