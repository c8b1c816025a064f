"""Cassandra ``.pomdp`` text format: import and export.

Supported (Tony Cassandra's format, as used by pomdp-solve / SARSOP examples):

- preamble: ``discount: x``, ``values: reward|cost`` (cost -> rewards negated),
  ``states: / actions: / observations:`` as a count (names ``s0..``, ``a0..``,
  ``o0..``) or a list of names, ``start:`` (S numbers, ``uniform``, or one
  state), ``start include: ...`` / ``start exclude: ...`` (uniform over the
  listed / the other states). Without ``start`` the belief is uniform.
- ``T: a : s : s' p``, ``T: a : s`` + S numbers, ``T: a`` + S*S numbers;
  ``O: a : s' : o p``, ``O: a : s'`` + Z numbers, ``O: a`` + S*Z numbers;
  ``identity`` / ``uniform`` in place of a row or matrix; ``*`` for every
  action / state / observation; states etc. by name or by index.
- ``R: a : s : s' : o v``, ``R: a : s : s'`` + Z values, ``R: a : s`` + S*Z values.
  Later lines overwrite earlier ones; unmentioned cells are 0.
- ``#`` comments; a UTF-8 byte-order mark at the start is ignored.
- Declared sizes are checked against the memory their dense tables need before any
  table is allocated (``io.check_declared_sizes``).

Rewards that depend on the observation are reduced to ``R[a, s, s']`` by the
expectation ``sum_o O[a, s', o] * R[a, s, s', o]`` (the value every solver
uses); when they do not (Tiger, Hallway) ``R[a, s, s']`` is taken as written.

Export (``write_pomdp``) writes names, ``start:``, T and O as one matrix per
action and the non-zero rewards as ``R: a : s : s' : * v`` lines (with ``*``
for s or s' where the reward does not vary with it), every number with
round-trip precision. Cassandra's format has no MDP: exporting an ``MDP``
raises ``ValueError`` (use POMDPX, which has ``fullyObs="true"``).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from .io import ModelFormatError, _num, _write_text, check_declared_sizes, finish
from .pomdp import DEFAULT_ATOL, MDP, POMDP

__all__ = ["parse_pomdp", "read_pomdp", "write_pomdp"]

_KEYWORDS = {"discount", "values", "states", "actions", "observations", "start", "T", "O", "R"}
_PREFIX = {"states": "s", "actions": "a", "observations": "o"}


class _Tokens:
    """Tokens (text, line) with ':' as its own token; comments removed."""

    def __init__(self, text: str, source):
        self.source = source
        self.toks: list[tuple[str, int]] = []
        for ln, line in enumerate(text.splitlines(), start=1):
            line = line.split("#", 1)[0]
            for m in re.finditer(r":|[^\s:]+", line):
                self.toks.append((m.group(0), ln))
        self.i = 0

    def peek(self, k=0):
        j = self.i + k
        return self.toks[j] if j < len(self.toks) else (None, self.toks[-1][1] if self.toks else 1)

    def next(self):
        t = self.peek()
        self.i += 1
        return t

    def at_keyword(self) -> bool:
        tok, _ = self.peek()
        if tok is None:
            return True
        if tok in _KEYWORDS and self.peek(1)[0] == ":":
            return True
        return tok == "start" and self.peek(1)[0] in ("include", "exclude") and self.peek(2)[0] == ":"

    def error(self, what, tok=None, line=None, element=None, expected=None):
        if line is None:
            line = self.peek()[1]
        return ModelFormatError(what, path=self.source, line=line, element=element, token=tok, expected=expected)

    def colon(self, element):
        tok, line = self.next()
        if tok != ":":
            raise self.error(f"unexpected {tok!r}" if tok else "unexpected end of file", tok, line, element, "':'")


def _number(tok, line, ts: _Tokens, element, expected):
    try:
        x = float(tok)
    except (TypeError, ValueError):
        x = math.nan
    if not math.isfinite(x) or (expected == "a probability" and x < 0):
        what = f"bad number {tok!r}" if tok is not None else "unexpected end of file"
        raise ts.error(what, tok, line, element, expected)
    return x


def _numbers(ts: _Tokens, n: int, element: str, expected: str) -> np.ndarray:
    """Exactly ``n`` numbers; a keyword or end of file before that is 'too few numbers'."""
    out = []
    start_line = ts.peek()[1]
    for k in range(n):
        if ts.at_keyword():
            tok, line = ts.peek()
            raise ts.error(f"too few numbers: got {k}", tok, line, element,
                           f"{n} numbers (the entry starts on line {start_line})")
        tok, line = ts.next()
        out.append(_number(tok, line, ts, element, expected))
    return np.array(out)


def _end_of_entry(ts: _Tokens, element):
    if not ts.at_keyword():
        tok, line = ts.peek()
        raise ts.error(f"unexpected token {tok!r} after the entry", tok, line, element,
                       "a keyword (discount:, values:, states:, actions:, observations:, start:, T:, O:, R:)")


def _index(tok, line, names, kind, ts, element):
    """Index list for a name, an integer index or '*'."""
    if tok == "*":
        return slice(None)
    if tok in names:
        return names.index(tok)
    if tok is not None and re.fullmatch(r"[0-9]+", tok) and int(tok) < len(names):
        return int(tok)
    shown = " ".join(names[:20]) + (" ..." if len(names) > 20 else "")
    raise ts.error(f"unknown {kind} {tok!r}", tok, line, element, f"'*', an index < {len(names)} or one of: {shown}")


def parse_pomdp(text: str | bytes, source: str = "<string>") -> POMDP:
    """Parse Cassandra ``.pomdp`` text into a float64 POMDP, as written (no normalisation/validation)."""
    if isinstance(text, bytes):
        text = text.decode("utf-8-sig", errors="replace")
    text = text.removeprefix("\ufeff")  # a UTF-8 byte-order mark
    ts = _Tokens(text, source)
    gamma, sign = None, 1.0
    names: dict[str, list[str] | int] = {}  # a count: names generated once the sizes are checked
    start_spec = None
    # ---- preamble
    while True:
        tok, line = ts.peek()
        if tok is None or tok in ("T", "O", "R"):
            break
        if not ts.at_keyword():
            raise ts.error(f"unexpected token {tok!r}", tok, line, None,
                           "a keyword (discount:, values:, states:, actions:, observations:, start:, T:, O:, R:)")
        ts.next()
        if tok == "start" and ts.peek()[0] in ("include", "exclude"):
            mode = ts.next()[0]
            ts.colon(f"start {mode}:")
            lst = []
            while not ts.at_keyword():
                lst.append(ts.next())
            if not lst:
                raise ts.error("empty list", None, line, f"start {mode}:", "one or more states")
            start_spec = (mode, lst, line)
            continue
        ts.colon(f"{tok}:")
        if tok == "discount":
            t, ln = ts.next()
            gamma = _number(t, ln, ts, "discount:", "a number in (0, 1]")
        elif tok == "values":
            t, ln = ts.next()
            if t not in ("reward", "cost"):
                raise ts.error(f"bad value type {t!r}", t, ln, "values:", "'reward' or 'cost'")
            sign = -1.0 if t == "cost" else 1.0
        elif tok in ("states", "actions", "observations"):
            lst = []
            while not ts.at_keyword():
                lst.append(ts.next())
            if not lst:
                raise ts.error("empty list", None, line, f"{tok}:", "a count or a list of names")
            if len(lst) == 1 and re.fullmatch(r"[0-9]+", lst[0][0]):
                n = int(lst[0][0])
                if n < 1:
                    raise ts.error(f"bad count {lst[0][0]!r}", lst[0][0], lst[0][1], f"{tok}:", "a positive integer")
                names[tok] = n
            else:
                nl = [t for t, _ in lst]
                dup = sorted({x for x in nl if nl.count(x) > 1})
                if dup:
                    raise ts.error(f"duplicate names {dup}", dup[0], line, f"{tok}:", "distinct names")
                names[tok] = nl
        elif tok == "start":
            lst = []
            while not ts.at_keyword():
                lst.append(ts.next())
            start_spec = ("vector", lst, line)
        else:
            raise ts.error(f"unexpected keyword {tok!r} in the preamble", tok, line, None,
                           "discount:, values:, states:, actions:, observations:, start:")
    for key in ("discount", "states", "actions", "observations"):
        if (key == "discount" and gamma is None) or (key != "discount" and key not in names):
            raise ModelFormatError(f"missing '{key}:'", path=source, line=ts.peek()[1], element=None,
                                   expected=f"a '{key}:' line before the T:/O:/R: entries")
    sizes = {k: v if isinstance(v, int) else len(v) for k, v in names.items()}
    check_declared_sizes(source, sizes["states"], sizes["actions"], sizes["observations"],
                         file_bytes=len(text.encode("utf-8", errors="replace")),
                         generated_names=sum(v for v in names.values() if isinstance(v, int)))
    for k, v in names.items():
        if isinstance(v, int):
            names[k] = [f"{_PREFIX[k]}{i}" for i in range(v)]
    sn, an, zn = names["states"], names["actions"], names["observations"]
    S, A, Z = len(sn), len(an), len(zn)
    # ---- start
    if start_spec is None:
        b0 = np.full(S, 1.0 / S)
    else:
        mode, lst, line = start_spec
        if mode == "vector":
            if len(lst) == 1 and lst[0][0] == "uniform":
                b0 = np.full(S, 1.0 / S)
            elif len(lst) == 1 and (S > 1 or lst[0][0] in sn):  # a single state, by name or index
                b0 = np.zeros(S)
                b0[_index(lst[0][0], lst[0][1], sn, "state", ts, "start:")] = 1.0
            else:
                if len(lst) != S:
                    raise ts.error(f"{len(lst)} numbers", None, line, "start:", f"{S} numbers, 'uniform' or a state")
                b0 = np.array([_number(t, ln, ts, "start:", "a probability") for t, ln in lst])
        else:
            mask = np.zeros(S, bool)
            for t, ln in lst:
                mask[_index(t, ln, sn, "state", ts, f"start {mode}:")] = True
            if mode == "exclude":
                mask = ~mask
            if not mask.any():
                raise ts.error("no state left", None, line, f"start {mode}:", "at least one state in the belief")
            b0 = mask / mask.sum()
    # ---- T, O, R
    T = np.zeros((A, S, S))
    O = np.zeros((A, S, Z))
    R3 = np.zeros((A, S, S))  # rewards while no entry depends on the observation
    R4 = None  # (A, S, S, Z), allocated at the first observation-dependent reward entry
    while True:
        tok, line = ts.peek()
        if tok is None:
            break
        if tok not in ("T", "O", "R") or ts.peek(1)[0] != ":":
            raise ts.error(f"unexpected token {tok!r}", tok, line, None, "T:, O: or R:")
        ts.next()
        el = f"{tok}:"
        ts.colon(el)
        if tok == "T":
            dims = [(an, "action"), (sn, "state"), (sn, "state")]
            arr, expected = T, "a probability"
        elif tok == "O":
            dims = [(an, "action"), (sn, "state"), (zn, "observation")]
            arr, expected = O, "a probability"
        else:
            dims = [(an, "action"), (sn, "state"), (sn, "state"), (zn, "observation")]
            arr, expected = None, "a number"  # chosen once the indices are known
        idx = []
        while True:
            t, ln = ts.next()
            if t is None:
                raise ts.error("unexpected end of file", None, ln, el, "an index, a name or '*'")
            nm, kind = dims[len(idx)]
            idx.append(_index(t, ln, nm, kind, ts, el))
            if len(idx) < len(dims) and ts.peek()[0] == ":":
                ts.next()
                continue
            break
        rest = dims[len(idx):]
        sizes = [len(nm) for nm, _ in rest]
        if tok == "R":
            if R4 is None and len(idx) == 4 and idx[3] == slice(None):
                arr, idx, rest, sizes = R3, idx[:3], [], []  # 'R: a : s : s\' : * v' needs no o axis
            else:
                if R4 is None:
                    R4 = np.repeat(R3[..., None], Z, axis=-1)
                arr = R4
        target = arr[tuple(idx)]  # shape: the '*' dims, then the ``rest`` dims
        word = ts.peek()[0]
        if word in ("identity", "uniform") and tok != "R":
            ts.next()
            if word == "uniform":
                if not rest:
                    raise ts.error("'uniform' needs a row or matrix entry", word, line, el, "a number")
                arr[tuple(idx)] = 1.0 / sizes[-1]
            else:
                if len(rest) != 2 or sizes[0] != sizes[1]:
                    raise ts.error("'identity' needs a square matrix entry", word, line, el,
                                   f"'{tok}: a identity' with a square matrix")
                arr[tuple(idx)] = np.eye(sizes[0])
        else:
            n = int(np.prod(sizes, dtype=np.int64)) if rest else 1
            vals = _numbers(ts, n, el, expected)
            block = vals.reshape(sizes) if rest else vals[0]
            arr[tuple(idx)] = np.broadcast_to(block, target.shape) if np.ndim(target) else block
        _end_of_entry(ts, el)
    if R4 is None:
        R = R3
    elif np.array_equal(R4, np.broadcast_to(R4[..., :1], R4.shape)):
        R = R4[..., 0].copy()
    else:
        R = np.einsum("astz,atz->ast", R4, O)
    name = Path(str(source)).stem if source and not str(source).startswith("<") else ""
    return POMDP(T=T, O=O, R=sign * R + 0.0, gamma=np.float64(gamma), b0=np.asarray(b0, np.float64),
                 states=tuple(sn), actions=tuple(an), observations=tuple(zn), name=name)


def read_pomdp(path, *, normalise: bool = True, atol: float = DEFAULT_ATOL) -> POMDP:
    """Read and validate a Cassandra file (see ``io.load_model`` for normalise/atol)."""
    text = Path(path).read_text(encoding="utf-8-sig", errors="replace")  # a leading BOM is dropped
    return finish(parse_pomdp(text, str(path)), str(path), normalise=normalise, atol=atol)


# --------------------------------------------------------------------------- writer


def _check_names(names, kind):
    for n in names:
        if (not n or re.search(r"[\s:#]", n) or n in ("*", "identity", "uniform", "reward", "cost")
                or re.fullmatch(r"[0-9]+", n) or n in _KEYWORDS):
            raise ValueError(f"Cassandra export: {kind} name {n!r} cannot be written "
                             "(no whitespace, ':', '#', '*', keyword or bare integer)")


def _names_line(names, prefix):
    if list(names) == [f"{prefix}{i}" for i in range(len(names))]:
        return str(len(names))
    return " ".join(names)


def write_pomdp(model: POMDP, path=None) -> str:
    """Cassandra text of an unbatched POMDP (exact round-trip); written to ``path`` if given."""
    if isinstance(model, MDP):
        raise ValueError("Cassandra export: the .pomdp format has no MDPs; save an MDP as .pomdpx "
                         '(fullyObs="true")')
    m = model.as_numpy()
    if m.batch_shape:
        raise ValueError(f"Cassandra export: model has batch shape {m.batch_shape}; export one model at a time")
    S, A, Z = m.n_states, m.n_actions, m.n_obs
    sn = list(m.states) if len(m.states) == S else [f"s{i}" for i in range(S)]
    an = list(m.actions) if len(m.actions) == A else [f"a{i}" for i in range(A)]
    zn = list(m.observations) if len(m.observations) == Z else [f"o{i}" for i in range(Z)]
    for names, kind in ((sn, "state"), (an, "action"), (zn, "observation")):
        _check_names(names, kind)
    row = lambda xs: " ".join(_num(x) for x in xs)  # noqa: E731
    out = [f"# {m.name or 'model'} (written by fabric_jax)",
           f"discount: {_num(m.gamma)}", "values: reward",
           f"states: {_names_line(sn, 's')}", f"actions: {_names_line(an, 'a')}",
           f"observations: {_names_line(zn, 'o')}", "", "start:", row(m.b0), ""]
    for a in range(A):
        out += [f"T: {an[a]}"] + [row(r) for r in m.T[a]] + [""]
    for a in range(A):
        out += [f"O: {an[a]}"] + [row(r) for r in m.O[a]] + [""]
    R = m.R
    for a in range(A):
        Ra = R[a]
        if np.array_equal(Ra, np.broadcast_to(Ra[:1, :], Ra.shape)):
            out += [f"R: {an[a]} : * : {sn[t]} : * {_num(Ra[0, t])}" for t in range(S) if Ra[0, t] != 0]
        elif np.array_equal(Ra, np.broadcast_to(Ra[:, :1], Ra.shape)):
            out += [f"R: {an[a]} : {sn[s]} : * : * {_num(Ra[s, 0])}" for s in range(S) if Ra[s, 0] != 0]
        else:
            out += [f"R: {an[a]} : {sn[s]} : {sn[t]} : * {_num(Ra[s, t])}"
                    for s in range(S) for t in range(S) if Ra[s, t] != 0]
    out.append("")
    text = "\n".join(out)
    if path is not None:
        _write_text(text, path)
    return text
