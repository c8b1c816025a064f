"""Load and save model files: POMDPX (APPL/DESPOT XML) and Cassandra ``.pomdp``.

``load_model(path)`` picks the format by suffix (case-insensitive):
``.pomdpx`` -> POMDPX (``fabric_jax.models.pomdpx``), ``.pomdp`` -> Cassandra
(``fabric_jax.models.cassandra``). Every loaded model goes through the same
finishing step (``finish``):

1. Stochastic rows (T, O) that are non-negative but do not sum to 1 within
   ``atol``: with ``normalise=True`` they are rescaled and one
   ``warnings.warn`` names the file and every rescaled row; with
   ``normalise=False`` the load is refused with ``ModelError``.
2. ``models.pomdp.check`` validates the result; ``ModelError.source`` is the file.
3. Values the float32 solvers cannot represent (``models.pomdp.float32_problems``: rewards
   beyond float32, a discount below 1 rounding to 1.0) are refused with ``ModelError``.

Declared sizes are checked before any table is allocated (``check_declared_sizes``): a
model whose dense tables would need more than ``model_memory_limit()`` is refused.

Arrays come back as float64 numpy; names are always filled (numbered variables
get ``s0..``, ``a0..``, ``o0..``) so that export -> import round-trips exactly.

Syntax errors raise ``ModelFormatError`` (a ``ValueError``) whose message names
the file, the line (where known), the element or keyword, the bad token and
what was expected, e.g.::

    beginner_tired_collaborative_typo.POMDPx:127: bad number '0s' in <ProbTable> (expected a probability)
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

from fabric_jax.fileio import atomic_write_text

from .pomdp import DEFAULT_ATOL, MDP, POMDP, ModelError, check, float32_problems, normalise_rows, validate

__all__ = ["ModelFormatError", "load_model", "save_model", "finish", "format_of", "check_declared_sizes",
           "check_declared_count",
           "model_memory_limit", "MAX_MODEL_BYTES_ENV"]

MAX_MODEL_BYTES_ENV = "FABRIC_JAX_MAX_MODEL_BYTES"  # bytes a model file's dense tables may take (default 4 GiB)
_DEFAULT_MAX_MODEL_BYTES = 4 << 30
_BYTES_PER_NAME = 80  # a generated name (a Python str) and its list slot


def _available_memory() -> int | None:
    """MemAvailable of /proc/meminfo in bytes (None where unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def model_memory_limit() -> tuple[int, str]:
    """(bytes, why): what a loaded model may take: ``$FABRIC_JAX_MAX_MODEL_BYTES`` (default 4 GiB),
    at most half the memory available now."""
    env = os.environ.get(MAX_MODEL_BYTES_ENV)
    try:
        cap = int(float(env)) if env else _DEFAULT_MAX_MODEL_BYTES
    except ValueError:
        cap = _DEFAULT_MAX_MODEL_BYTES
    why = f"set by ${MAX_MODEL_BYTES_ENV}" if env else f"the default cap; ${MAX_MODEL_BYTES_ENV} raises it"
    avail = _available_memory()
    if avail is not None and avail // 2 < cap:
        return avail // 2, f"half the {fmt_bytes(avail)} of memory available"
    return cap, why


def fmt_bytes(n: float) -> str:
    """1536 -> '1.5 KiB'."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} PiB"  # pragma: no cover


def check_declared_count(source, kind: str, n: int, *, line: int | None = None) -> None:
    """Refuse a declared count of states/actions/observations (``kind``) whose names and smallest dense
    tables (the other sizes 1) already exceed ``model_memory_limit`` (``ModelFormatError``)."""
    dims = {"states": (n, 1, 1), "actions": (1, n, 1), "observations": (1, 1, n)}[kind]
    try:
        check_declared_sizes(source, *dims, generated_names=n, line=line)
    except ModelFormatError as e:
        need = e.what.split("need about ", 1)[1]
        raise ModelFormatError(f"declares {n} {kind}: its names and tables need at least {need}", path=source,
                               line=line) from None


def check_declared_sizes(source, n_states: int, n_actions: int, n_obs: int, *, file_bytes: int | None = None,
                         generated_names: int = 0, line: int | None = None) -> None:
    """Refuse a model whose declared sizes need more memory than ``model_memory_limit`` before any
    table is allocated: T and R (A, S, S) and O (A, S, Z) in float64, twice (parsing and checking),
    plus ``generated_names`` numbered names. Raises ``ModelFormatError`` naming the sizes, the
    estimate, the file's size and the limit."""
    S, A, Z = int(n_states), int(n_actions), int(n_obs)
    need = 2 * 8 * A * S * (2 * S + Z) + _BYTES_PER_NAME * int(generated_names)
    limit, why = model_memory_limit()
    if need > limit:
        size = f"a {file_bytes}-byte file declaring " if file_bytes is not None else "declared "
        raise ModelFormatError(
            f"{size}{S} states, {A} actions, {Z} observations: its dense tables need about {fmt_bytes(need)}, "
            f"more than the {fmt_bytes(limit)} allowed ({why})", path=source, line=line)


class ModelFormatError(ValueError):
    """A model file could not be parsed.

    Attributes: ``path`` (str), ``line`` (int or None), ``element`` (XML element
    or Cassandra keyword, or None), ``token`` (the offending text, or None),
    ``expected`` (what would have been accepted, or None).
    """

    def __init__(self, what: str, *, path, line: int | None = None, element: str | None = None,
                 token: str | None = None, expected: str | None = None):
        self.path = str(path)
        self.line = line
        self.element = element
        self.token = token
        self.expected = expected
        self.what = what
        where = self.path + (f":{line}" if line is not None else "")
        msg = f"{where}: {what}"
        if element:  # POMDPX elements as <Tag>; Cassandra keywords and JSON fields quoted
            xml_tag = element == "pomdpx" or (element[:1].isupper() and element.isalnum())
            msg += f" in <{element}>" if xml_tag else f" in '{element}'"
        if expected:
            msg += f" (expected {expected})"
        super().__init__(msg)


def format_of(path) -> str:
    """'pomdpx' or 'cassandra' from the file suffix (case-insensitive); ValueError otherwise."""
    suffix = Path(path).suffix.lower()
    if suffix == ".pomdpx":
        return "pomdpx"
    if suffix == ".pomdp":
        return "cassandra"
    raise ValueError(f"{path}: unknown model file suffix {Path(path).suffix!r} (expected .pomdpx or .pomdp)")


def finish(model: POMDP | MDP, source: str, *, normalise: bool = True, atol: float = DEFAULT_ATOL):
    """Normalise (with a warning) or refuse rows not summing to 1, then validate. See module doc."""
    model = model.as_numpy()
    problems = validate(model, atol)
    row_problems = [p for p in problems if p.field in ("T", "O") and "row sums to" in p.message]
    if row_problems:
        if not normalise:
            raise ModelError(problems, source)
        model, fixed = normalise_rows(model, atol)
        if fixed:
            rows = "\n".join(f"  - {p}" for p in fixed)
            warnings.warn(f"{source}: {len(fixed)} row(s) did not sum to 1 within {atol:g} and were rescaled:\n{rows}",
                          stacklevel=3)
    model = check(model, atol, source=source)
    f32 = float32_problems(model)  # finite in float64 but not in the float32 solvers
    if f32:
        raise ModelError(f32, source)
    return model


def load_model(path, *, normalise: bool = True, atol: float = DEFAULT_ATOL) -> POMDP | MDP:
    """Read a POMDPX or Cassandra file into a validated float64 ``POMDP`` (or ``MDP``; a factored POMDPX too
    large to read flat gives a ``SparsePOMDP``, see ``pomdpx.parse_pomdpx``)."""
    fmt = format_of(path)
    if fmt == "pomdpx":
        from .pomdpx import read_pomdpx

        return read_pomdpx(path, normalise=normalise, atol=atol)
    from .cassandra import read_pomdp

    return read_pomdp(path, normalise=normalise, atol=atol)


def save_model(model: POMDP | MDP, path) -> str:
    """Write ``model`` to ``path`` in the format its suffix names; returns the text written."""
    fmt = format_of(path)
    if fmt == "pomdpx":
        from .pomdpx import write_pomdpx

        return write_pomdpx(model, path)
    from .cassandra import write_pomdp

    return write_pomdp(model, path)


def _write_text(text: str, path, encoding: str = "utf-8") -> None:
    """Write atomically (temp file + rename) so a crash never leaves half a model file."""
    atomic_write_text(path, text, encoding=encoding)


def _num(x: float) -> str:
    """Shortest text that reads back as exactly the same float64."""
    x = float(x)
    if x == 0.0:
        return "0"
    if x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x)
