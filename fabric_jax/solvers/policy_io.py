"""Read and write alpha-vector policies in APPL/SARSOP's ``.policy`` XML format.

The format (what ``pomdpsol`` writes and ``pomdpsim``/``pomdpeval`` read)::

    <?xml version="1.0" encoding="ISO-8859-1"?>
    <Policy version="0.1" type="value" model="NAME" xmlns:xsi="..." xsi:noNamespaceSchemaLocation="policyx.xsd">
    <AlphaVector vectorLength="S" numObsValue="1" numVectors="K">
    <Vector action="a" obsValue="0">v_0 v_1 ... v_{S-1} </Vector>
    ...
    </AlphaVector> </Policy>

``action`` is the 0-based action index in the model file's order, ``obsValue``
the value of the fully observed state variable (always 0 for a flat POMDP:
``numObsValue="1"``). Sparse vectors (``<SparseVector>`` with ``<Entry>i v</Entry>``
children) are read as well. Policies with ``numObsValue = X > 1`` (SARSOP's MOMDP form for
factored models with fully observed variables) need the model: vector entries are the hidden
part at observed value ``obsValue``; the flat vector is that block, and min R / (1 - gamma) (a
value no policy goes below, so still a lower bound) at the other observed values.
``write_policy(..., observed_values=X)`` writes that form.

A policy file carries no bounds. ``read_policy`` therefore sets ``upper = +inf``
(no upper bound known) and ``lower`` to the value of the vectors at the model's
``b0`` when a model is given (the vectors are a lower bound there), else ``-inf``
(unknown). ``iterations = 0`` and ``converged = False`` mark a policy that was
read, not solved. These are the documented "unknown" sentinels; no NaN is used.
"""

from __future__ import annotations

import math
import xml.parsers.expat
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from fabric_jax.fileio import atomic_write_text
from fabric_jax.solvers.policy import Policy

__all__ = ["PolicyFileError", "write_policy", "read_policy", "policy_to_xml", "parse_policy"]

_XSI = "http://www.w3.org/2001/XMLSchema-instance"


class PolicyFileError(ValueError):
    """A policy file could not be read or written; the message names the file, line and element."""


# --------------------------------------------------------------------------- writing


def _valid_vectors(policy: Policy, source: str):
    alphas = np.asarray(policy.alphas, dtype=np.float64)
    actions = np.asarray(policy.actions)
    valid = np.asarray(policy.valid, dtype=bool)
    if alphas.ndim != 2:
        raise PolicyFileError(f"{source}: policy alphas have shape {alphas.shape}; expected one unbatched policy (K, S)")
    if actions.shape != alphas.shape[:1] or valid.shape != alphas.shape[:1]:
        raise PolicyFileError(
            f"{source}: policy actions {actions.shape} / valid {valid.shape} do not match alphas {alphas.shape}"
        )
    if not valid.any():
        raise PolicyFileError(f"{source}: policy has no valid alpha vector")
    idx = np.nonzero(valid)[0]
    alphas, actions = alphas[idx], actions[idx]
    bad = ~np.isfinite(alphas)
    if bad.any():
        k, s = map(int, np.argwhere(bad)[0])
        raise PolicyFileError(
            f"{source}: alpha vector {int(idx[k])} entry {s} is {alphas[k, s]} (expected a finite number)"
        )
    if np.any(actions < 0):
        k = int(np.nonzero(actions < 0)[0][0])
        raise PolicyFileError(f"{source}: alpha vector {int(idx[k])} has action {int(actions[k])} (expected >= 0)")
    return alphas, actions.astype(np.int64)


def policy_to_xml(policy: Policy, model_name: str = "", source: str = "<policy>", observed_values: int = 1) -> str:
    """The ``.policy`` XML text of an unbatched policy (valid vectors only, in slot order).

    observed_values: X > 1 writes SARSOP's MOMDP form for a factored model whose flat states are
    X fully observed values (major) times the hidden part (``models.pomdpx`` reads them so):
    each vector once per observed value x, restricted to its states, ``obsValue=x``."""
    alphas, actions = _valid_vectors(policy, source)
    k, s = alphas.shape
    if observed_values > 1:
        if s % observed_values:
            raise PolicyFileError(f"{source}: {s} states are not {observed_values} observed values x a hidden part")
        y = s // observed_values
        return _momdp_xml(alphas, actions, model_name, observed_values, y)
    name = escape(model_name, {'"': "&quot;"})
    lines = [
        '<?xml version="1.0" encoding="ISO-8859-1"?>',
        f'<Policy version="0.1" type="value" model="{name}" xmlns:xsi="{_XSI}" '
        'xsi:noNamespaceSchemaLocation="policyx.xsd">',
        f'<AlphaVector vectorLength="{s}" numObsValue="1" numVectors="{k}">',
    ]
    for a, vec in zip(actions, alphas):
        # repr() is the shortest text that reads back to the same float64; APPL's
        # reader splits on whitespace, so every value is followed by a space.
        body = "".join(f"{float(v)!r} " for v in vec)
        lines.append(f'<Vector action="{int(a)}" obsValue="0">{body}</Vector>')
    lines.append("</AlphaVector> </Policy>")
    return "\n".join(lines) + "\n"


def _momdp_xml(alphas, actions, model_name, n_x, y):
    name = escape(model_name, {'"': "&quot;"})
    lines = ['<?xml version="1.0" encoding="ISO-8859-1"?>',
             f'<Policy version="0.1" type="value" model="{name}" xmlns:xsi="{_XSI}" '
             'xsi:noNamespaceSchemaLocation="policyx.xsd">',
             f'<AlphaVector vectorLength="{y}" numObsValue="{n_x}" numVectors="{len(alphas) * n_x}">']
    for x in range(n_x):
        for a, vec in zip(actions, alphas):
            body = "".join(f"{float(v)!r} " for v in vec[x * y:(x + 1) * y])
            lines.append(f'<Vector action="{int(a)}" obsValue="{x}">{body}</Vector>')
    lines.append("</AlphaVector> </Policy>")
    return "\n".join(lines) + "\n"


def write_policy(policy: Policy, path, model_name: str = "", observed_values: int = 1) -> Path:
    """Write ``policy`` to ``path`` in SARSOP's ``.policy`` format, atomically (``observed_values``: see
    ``policy_to_xml``). Returns the path."""
    text = policy_to_xml(policy, model_name, source=str(path), observed_values=observed_values)
    return atomic_write_text(path, text, encoding="iso-8859-1", errors="xmlcharrefreplace")


# --------------------------------------------------------------------------- reading


class _Elem:
    __slots__ = ("tag", "attrs", "line", "text", "children")

    def __init__(self, tag, attrs, line):
        self.tag, self.attrs, self.line = tag, attrs, line
        self.text: list[str] = []
        self.children: list[_Elem] = []


def _parse_tree(data: bytes | str, source: str) -> _Elem:
    """A tiny element tree that keeps the line number of every element (expat; str input is read as UTF-8)."""
    parser = xml.parsers.expat.ParserCreate()
    root_holder: list[_Elem] = []
    stack: list[_Elem] = []

    def start(tag, attrs):
        el = _Elem(tag, attrs, parser.CurrentLineNumber)
        if stack:
            stack[-1].children.append(el)
        else:
            root_holder.append(el)
        stack.append(el)

    def end(tag):
        stack.pop()

    def chars(text):
        if stack:
            stack[-1].text.append(text)

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.CharacterDataHandler = chars
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as e:
        raise PolicyFileError(
            f"{source}:{e.lineno}:{e.offset}: not well-formed XML ({xml.parsers.expat.ErrorString(e.code)})"
        ) from None
    if not root_holder:
        raise PolicyFileError(f"{source}: empty document")
    return root_holder[0]


def _int_attr(el: _Elem, name: str, source: str, required: bool = True) -> int | None:
    if name not in el.attrs:
        if required:
            raise PolicyFileError(f"{source}:{el.line}: <{el.tag}> has no attribute {name!r}")
        return None
    raw = el.attrs[name]
    try:
        return int(raw.strip())
    except ValueError:
        raise PolicyFileError(f"{source}:{el.line}: <{el.tag}> attribute {name}={raw!r} is not an integer") from None


def _float(tok: str, el: _Elem, what: str, source: str) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise PolicyFileError(f"{source}:{el.line}: <{el.tag}> {what}: token {tok!r} is not a number") from None
    if not math.isfinite(v):
        raise PolicyFileError(f"{source}:{el.line}: <{el.tag}> {what}: value {tok!r} is not finite")
    return v


def parse_policy(data: bytes | str, source: str = "<policy>", model=None) -> Policy:
    """Parse ``.policy`` XML text into a ``Policy`` (see the module docstring for the bounds)."""
    root = _parse_tree(data, source)
    if root.tag != "Policy":
        raise PolicyFileError(f"{source}:{root.line}: root element is <{root.tag}>, expected <Policy>")
    ptype = root.attrs.get("type", "value")
    if ptype != "value":
        raise PolicyFileError(f"{source}:{root.line}: <Policy type={ptype!r}>: only type=\"value\" is supported")
    avs = [c for c in root.children if c.tag == "AlphaVector"]
    if len(avs) != 1:
        raise PolicyFileError(f"{source}:{root.line}: <Policy> has {len(avs)} <AlphaVector> elements, expected 1")
    av = avs[0]
    length = _int_attr(av, "vectorLength", source)
    if length is None or length <= 0:
        raise PolicyFileError(f"{source}:{av.line}: <AlphaVector> vectorLength={length} (expected > 0)")
    n_obs_value = _int_attr(av, "numObsValue", source, required=False) or 1
    if n_obs_value < 1:
        raise PolicyFileError(f"{source}:{av.line}: <AlphaVector> numObsValue={n_obs_value} (expected >= 1)")
    if n_obs_value > 1:  # MOMDP: vectors over the hidden part, per value of the fully observed part
        if model is None:
            raise PolicyFileError(f"{source}:{av.line}: <AlphaVector> numObsValue={n_obs_value} (a factored MOMDP "
                                  "policy): pass the model to map its vectors onto the flat states")
        if n_obs_value * length != model.n_states:
            raise PolicyFileError(
                f"{source}:{av.line}: <AlphaVector> numObsValue={n_obs_value} x vectorLength={length} = "
                f"{n_obs_value * length} but model {model.name!r} has {model.n_states} states")
    n_vectors = _int_attr(av, "numVectors", source, required=False)
    if model is not None and n_obs_value == 1 and length != model.n_states:
        raise PolicyFileError(
            f"{source}:{av.line}: <AlphaVector> vectorLength={length} but model {model.name!r} has {model.n_states} states"
        )

    alphas, actions = [], []
    for el in av.children:
        if el.tag not in ("Vector", "SparseVector"):
            raise PolicyFileError(f"{source}:{el.line}: unexpected element <{el.tag}> in <AlphaVector>")
        a = _int_attr(el, "action", source)
        ov = _int_attr(el, "obsValue", source)
        if a < 0 or (model is not None and a >= model.n_actions):
            limit = f" (model has {model.n_actions} actions)" if model is not None else ""
            raise PolicyFileError(f"{source}:{el.line}: <{el.tag}> action={a} is out of range{limit}")
        if not 0 <= ov < n_obs_value:
            raise PolicyFileError(f"{source}:{el.line}: <{el.tag}> obsValue={ov} (expected 0..{n_obs_value - 1}: "
                                  f"numObsValue is {n_obs_value})")
        vec = np.zeros(length, dtype=np.float64)
        if el.tag == "Vector":
            toks = "".join(el.text).split()
            if len(toks) != length:
                raise PolicyFileError(
                    f"{source}:{el.line}: <Vector> has {len(toks)} values, vectorLength is {length}"
                )
            for i, tok in enumerate(toks):
                vec[i] = _float(tok, el, f"entry {i}", source)
        else:
            for ent in el.children:
                if ent.tag != "Entry":
                    raise PolicyFileError(f"{source}:{ent.line}: unexpected element <{ent.tag}> in <SparseVector>")
                toks = "".join(ent.text).split()
                if len(toks) != 2:
                    raise PolicyFileError(f"{source}:{ent.line}: <Entry> needs 'index value', got {''.join(ent.text)!r}")
                try:
                    i = int(toks[0])
                except ValueError:
                    raise PolicyFileError(f"{source}:{ent.line}: <Entry> index {toks[0]!r} is not an integer") from None
                if not 0 <= i < length:
                    raise PolicyFileError(f"{source}:{ent.line}: <Entry> index {i} out of range 0..{length - 1}")
                vec[i] = _float(toks[1], ent, "value", source)
        if n_obs_value > 1:  # flat vector: the hidden part at its observed value, a lower bound elsewhere
            flat = np.full(n_obs_value * length, _worst_value(model))
            flat[ov * length:(ov + 1) * length] = vec
            vec = flat
        alphas.append(vec)
        actions.append(a)
    if not alphas:
        raise PolicyFileError(f"{source}:{av.line}: <AlphaVector> holds no vectors")
    if n_vectors is not None and n_vectors != len(alphas):
        raise PolicyFileError(
            f"{source}:{av.line}: <AlphaVector> numVectors={n_vectors} but {len(alphas)} vectors follow"
        )

    alphas_np = np.stack(alphas)
    lower = -np.inf
    names: tuple[str, ...] = ()
    if model is not None:
        lower = float(np.max(alphas_np @ np.asarray(model.b0, dtype=np.float64)))
        names = tuple(model.actions)
    return Policy(
        alphas=alphas_np.astype(np.float32),
        actions=np.asarray(actions, dtype=np.int32),
        valid=np.ones(len(alphas), dtype=bool),
        lower=np.float32(lower),
        upper=np.float32(np.inf),
        iterations=np.int32(0),
        converged=np.bool_(False),
        action_names=names,
    )


def _worst_value(model) -> float:
    """min R / (1 - gamma): no policy's value is lower, so it completes a MOMDP vector as a lower bound."""
    g = float(np.asarray(model.gamma))
    return float(np.min(np.asarray(model.R, np.float64))) / (1.0 - g) if g < 1 else -1e30


def read_policy(path, model=None) -> Policy:
    """Read a ``.policy`` file. With ``model`` the shapes are checked and ``lower`` is the value at ``b0``."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise PolicyFileError(f"{path}: cannot read policy file ({e.strerror or e})") from None
    return parse_policy(data, source=str(path), model=model)
