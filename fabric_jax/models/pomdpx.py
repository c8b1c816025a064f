"""POMDPX (APPL / DESPOT XML) import and export: flat models, and factored ones read flat.

Supported subset (what the reference files and SARSOP's examples use):

- one ``<StateVar vnamePrev vnameCurr fullyObs>``, at most one ``<ObsVar>``,
  one ``<ActionVar>``, ``<RewardVar>``s; values as ``<ValueEnum>`` (names) or
  ``<NumValues>`` (numbered: states ``s0..``, actions ``a0..``, observations
  ``o0..``; ``s<i>`` is accepted for any numbered variable in an Instance).
- ``<CondProb>`` / ``<Func>`` with ``<Parameter type="TBL">`` entries. In an
  ``<Instance>`` (one token per ``<Parent>`` variable, then the ``<Var>``): a
  value name, ``*`` (every value, same number) or ``-`` (every value, the
  table lists one number per value, row-major over the ``-`` positions).
  ``<ProbTable>`` holds numbers, ``identity`` (two ``-`` positions of equal
  size) or ``uniform``. Later entries overwrite earlier ones; cells no entry
  mentions are 0.
- ``fullyObs="true"`` without an ``<ObsVar>`` gives an ``MDP``.
- Factored models (several ``<StateVar>`` and/or ``<ObsVar>``, one CPT per variable) are read
  into the flat model over the product of the variables (``_parse_factored`` says the order);
  where the flat T would exceed ``MAX_FLAT_ENTRIES`` (or with ``sparse=True``) into a ``SparsePOMDP``
  (successor lists; needs state CPTs whose parents are the action and the previous slice).
  Export writes flat models only.
- Rewards: ``<Func>`` parents among action, ``vnamePrev``, ``vnameCurr``; the
  result is ``R[a, s, s']`` broadcast over the missing ones (the reference
  files give (action, next state)). Several ``<Func>`` add up.

``parse_pomdpx`` returns the model as written (not normalised or validated);
``read_pomdpx`` applies ``io.finish`` (normalise-with-warning or refuse, then
``check``). Errors: ``io.ModelFormatError`` naming file, line, element, token.

Export (``write_pomdpx``) writes every number with round-trip precision, T and
O as one ``a - -`` table per action, the reward on the most compact exact
parents ((a, s') if it does not vary with s, (a, s) if it does not vary with
s', else (a, s, s')), so export -> import gives identical arrays and names.
"""

from __future__ import annotations

import functools
import math
import re
import xml.parsers.expat
from pathlib import Path

import numpy as np

from .io import ModelFormatError, _num, _write_text, check_declared_count, finish
from .pomdp import DEFAULT_ATOL, MDP, POMDP, ModelError, SparsePOMDP, check, float32_problems

__all__ = ["parse_pomdpx", "read_pomdpx", "write_pomdpx"]


# --------------------------------------------------------------------------- XML tree with line numbers


class _Node:
    __slots__ = ("tag", "attrs", "line", "children", "parts", "text_line")

    def __init__(self, tag, attrs, line):
        self.tag, self.attrs, self.line = tag, attrs, line
        self.children: list[_Node] = []
        self.parts: list[str] = []
        self.text_line: int | None = None

    @property
    def text(self) -> str:
        return "".join(self.parts)

    def find(self, tag):
        for c in self.children:
            if c.tag == tag:
                return c
        return None

    def findall(self, tag):
        return [c for c in self.children if c.tag == tag]

    def tokens(self):
        """(token, line) for every whitespace-separated token of the direct text."""
        text = self.text
        base = self.text_line if self.text_line is not None else self.line
        out = []
        for m in re.finditer(r"\S+", text):
            out.append((m.group(0), base + text.count("\n", 0, m.start())))
        return out


def _reward_function(section, rnames, source):
    """The optional <RewardFunction>, refused when the model declares no <RewardVar> for it."""
    rf = section("RewardFunction", required=False)
    if rf is not None and not rnames:
        raise ModelFormatError("<RewardFunction> but no <RewardVar>", path=source, line=rf.line,
                               element="Variable", expected="a <RewardVar vname=...>")
    return rf


def _section(root, source, tag, required=True):
    """The <tag> child of the <pomdpx> root, or a ModelFormatError naming the file and line if it is required."""
    node = root.find(tag)
    if node is None and required:
        raise ModelFormatError(f"missing <{tag}>", path=source, line=root.line, element="pomdpx",
                               expected=f"a <{tag}> section")
    return node


def _parse_xml(data, source) -> _Node:
    if isinstance(data, str):
        parser = xml.parsers.expat.ParserCreate(encoding="utf-8")
        data = data.encode("utf-8")
    else:
        parser = xml.parsers.expat.ParserCreate()
    stack: list[_Node] = []
    root: list[_Node] = []

    def start(tag, attrs):
        node = _Node(tag, attrs, parser.CurrentLineNumber)
        if stack:
            stack[-1].children.append(node)
        else:
            root.append(node)
        stack.append(node)

    def end(tag):
        stack.pop()

    def chars(text):
        if stack:
            node = stack[-1]
            if node.text_line is None:
                node.text_line = parser.CurrentLineNumber
            node.parts.append(text)

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.CharacterDataHandler = chars
    parser.buffer_text = False  # so CurrentLineNumber in chars() is where each chunk starts
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as e:
        raise ModelFormatError(f"XML is not well-formed: {xml.parsers.expat.ErrorString(e.code)}",
                               path=source, line=e.lineno, expected="well-formed POMDPX XML") from None
    if not root or root[0].tag != "pomdpx":
        tag = root[0].tag if root else None
        raise ModelFormatError(f"root element is <{tag}>", path=source, line=root[0].line if root else None,
                               expected="<pomdpx>")
    return root[0]


# --------------------------------------------------------------------------- reader


class _Var:
    def __init__(self, kind, names, numbered):
        self.kind, self.names, self.numbered = kind, list(names), numbered
        self.index = {n: i for i, n in enumerate(self.names)}
        if numbered:
            for i in range(len(self.names)):
                self.index.setdefault(f"s{i}", i)

    @property
    def size(self):
        return len(self.names)


_PREFIX = {"state": "s", "action": "a", "obs": "o"}


def _values(node: _Node, kind: str, source) -> _Var:
    enum, num = node.find("ValueEnum"), node.find("NumValues")
    if enum is not None:
        names = [t for t, _ in enum.tokens()]
        if not names:
            raise ModelFormatError("empty value list", path=source, line=enum.line, element="ValueEnum",
                                   expected="at least one value name")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ModelFormatError(f"duplicate value names {dup}", path=source, line=enum.line,
                                   element="ValueEnum", expected="distinct names")
        return _Var(kind, names, False)
    if num is not None:
        toks = num.tokens()
        if len(toks) != 1 or not re.fullmatch(r"[0-9]+", toks[0][0]) or int(toks[0][0]) < 1:
            tok = toks[0][0] if toks else ""
            raise ModelFormatError(f"bad count {tok!r}", path=source, line=toks[0][1] if toks else num.line,
                                   element="NumValues", token=tok, expected="a positive integer")
        n = int(toks[0][0])
        check_declared_count(  # before the names and tables are allocated
            source, {"state": "states", "action": "actions", "obs": "observations"}[kind], n, line=toks[0][1])
        return _Var(kind, [f"{_PREFIX[kind]}{i}" for i in range(n)], True)
    raise ModelFormatError("no values", path=source, line=node.line, element=node.tag,
                           expected="<ValueEnum> or <NumValues>")


def _number(tok, line, source, element, expected):
    try:
        x = float(tok)
    except ValueError:
        x = math.nan
    if not math.isfinite(x) or (expected == "a probability" and x < 0):
        raise ModelFormatError(f"bad number {tok!r}", path=source, line=line, element=element, token=tok,
                               expected=expected)
    return x


def _fill_table(param: _Node, dims, vars_, source, *, prob: bool):
    """Array over ``dims`` (parents..., var) filled from the TBL entries of ``param``."""
    shape = tuple(v.size for v in vars_)
    arr = np.zeros(shape, dtype=np.float64)
    ptype = param.attrs.get("type", "TBL")
    if ptype != "TBL":
        raise ModelFormatError(f"unsupported parameter type {ptype!r}", path=source, line=param.line,
                               element="Parameter", token=ptype, expected='type="TBL"')
    table_tag = "ProbTable" if prob else "ValueTable"
    for entry in param.findall("Entry"):
        inst = entry.find("Instance")
        table = entry.find(table_tag)
        if inst is None or table is None:
            missing = "Instance" if inst is None else table_tag
            raise ModelFormatError(f"<Entry> without <{missing}>", path=source, line=entry.line, element="Entry",
                                   expected=f"<Instance> and <{table_tag}>")
        itoks = inst.tokens()
        if len(itoks) != len(vars_):
            raise ModelFormatError(f"{len(itoks)} token(s) in instance '{' '.join(t for t, _ in itoks)}'",
                                   path=source, line=inst.text_line or inst.line, element="Instance",
                                   expected=f"{len(vars_)}, one per variable: {' '.join(dims)}")
        index, marks = [], []
        for (tok, line), var, dim in zip(itoks, vars_, dims):
            if tok in ("*", "-"):
                index.append(slice(None))
                marks.append(tok)
            elif tok in var.index:
                index.append(var.index[tok])
            else:
                known = " ".join(var.names[:20]) + (" ..." if var.size > 20 else "")
                raise ModelFormatError(f"unknown {var.kind} {tok!r} for variable {dim}", path=source, line=line,
                                       element="Instance", token=tok, expected=f"one of: {known}, '*' or '-'")
        free = [i for i, tok in enumerate(t for t, _ in itoks) if tok in ("*", "-")]
        sub_shape = [shape[i] for i in free]
        dash_shape = [shape[i] if itoks[i][0] == "-" else 1 for i in free]
        n_expected = int(np.prod([s for s, m in zip(sub_shape, marks) if m == "-"], dtype=np.int64))
        vtoks = table.tokens()
        tline = table.text_line or table.line
        if not vtoks:
            raise ModelFormatError("empty table", path=source, line=tline, element=table_tag,
                                   expected=f"{n_expected} number(s)")
        word = vtoks[0][0]
        if prob and word in ("identity", "uniform") and len(vtoks) == 1:
            if word == "uniform":
                vals = np.full(sub_shape, 1.0 / shape[-1])
            else:
                dash = [k for k, m in enumerate(marks) if m == "-"]
                if len(dash) != 2 or sub_shape[dash[0]] != sub_shape[dash[1]]:
                    raise ModelFormatError("'identity' needs exactly two '-' positions of equal size",
                                           path=source, line=tline, element=table_tag, token=word,
                                           expected="an instance such as 'a - -'")
                n = sub_shape[dash[0]]
                eye_shape = [n if k in dash else 1 for k in range(len(sub_shape))]
                vals = np.broadcast_to(np.eye(n).reshape(eye_shape), sub_shape)
            arr[tuple(index)] = vals
            continue
        if re.fullmatch(r"[A-Za-z_]\w*", word) and len(vtoks) == 1 and word not in ("nan", "inf", "infinity"):
            exp = "numbers, 'identity' or 'uniform'" if prob else "numbers"
            raise ModelFormatError(f"unknown shorthand {word!r}", path=source, line=vtoks[0][1],
                                   element=table_tag, token=word, expected=exp)
        expected = "a probability" if prob else "a number"
        vals = np.array([_number(t, ln, source, table_tag, expected) for t, ln in vtoks])
        if vals.size != n_expected:
            raise ModelFormatError(f"{vals.size} number(s) for instance '{' '.join(t for t, _ in itoks)}'",
                                   path=source, line=tline, element=table_tag,
                                   expected=f"{n_expected}, one per value of the '-' positions")
        arr[tuple(index)] = np.broadcast_to(vals.reshape(dash_shape), sub_shape)
    return arr


def _to_canonical(arr, dims, canon, sizes):
    """Transpose ``arr`` over ``dims`` into ``canon`` order, broadcasting missing dims."""
    present = [d for d in canon if d in dims]
    arr = np.transpose(arr, [dims.index(d) for d in present])
    shape = [sizes[d] if d in dims else 1 for d in canon]
    return np.array(np.broadcast_to(arr.reshape(shape), [sizes[d] for d in canon]), dtype=np.float64)


def _condprob(section: _Node, tag, var_name, allowed, varmap, source, *, prob=True):
    """(array, dims) for the single CondProb/Func of ``section`` defining ``var_name``."""
    items = [c for c in section.children if c.tag == tag]
    if not items:
        raise ModelFormatError(f"no <{tag}>", path=source, line=section.line, element=section.tag,
                               expected=f"a <{tag}> for {var_name}")
    out = []
    for item in items:
        var = item.find("Var")
        par = item.find("Parent")
        param = item.find("Parameter")
        for node, name in ((var, "Var"), (par, "Parent"), (param, "Parameter")):
            if node is None:
                raise ModelFormatError(f"<{tag}> without <{name}>", path=source, line=item.line, element=tag,
                                       expected="<Var>, <Parent> and <Parameter>")
        vtoks = var.tokens()
        vname = vtoks[0][0] if vtoks else ""
        if len(vtoks) != 1 or vname not in var_name:
            raise ModelFormatError(f"variable {vname!r}", path=source, line=var.text_line or var.line, element="Var",
                                   token=vname, expected=" or ".join(var_name))
        ptoks = [(t, ln) for t, ln in par.tokens() if t != "null"]
        parents = [t for t, _ in ptoks]
        dims = []
        for p, line in ptoks:
            if p not in varmap or varmap[p][0] not in allowed:
                raise ModelFormatError(f"parent {p!r}", path=source, line=line, element="Parent", token=p,
                                       expected="one of: " + " ".join(k for k, v in varmap.items() if v[0] in allowed))
            dims.append(varmap[p][0])
        vars_ = [varmap[p][1] for p in parents]
        if prob:  # a CondProb's instance ends with the child variable; a Func's names only the parents
            dims.append(varmap[vname][0])
            vars_.append(varmap[vname][1])
        out.append((_fill_table(param, dims, vars_, source, prob=prob), dims))
    return out


def parse_pomdpx(text: str | bytes, source: str = "<string>", sparse="auto") -> POMDP | MDP | SparsePOMDP:
    """Parse POMDPX text into a float64 POMDP (or MDP), as written: no normalisation or validation.

    sparse (factored models only): True gives a ``SparsePOMDP`` (successor lists from the per-variable CPTs,
    expected rewards; never the flat (A, S, S) tables), "auto" when the flat T would exceed
    ``MAX_FLAT_ENTRIES`` entries, False never (such a model is then refused)."""
    root = _parse_xml(text, source)
    disc = root.find("Discount")
    if disc is None:
        raise ModelFormatError("missing <Discount>", path=source, line=root.line, element="pomdpx",
                               expected="a <Discount> element with the discount factor")
    dt = disc.tokens()
    if len(dt) != 1:
        raise ModelFormatError(f"{len(dt)} token(s)", path=source, line=disc.line, element="Discount",
                               expected="one number")
    gamma = _number(dt[0][0], dt[0][1], source, "Discount", "a number in (0, 1]")
    variable = root.find("Variable")
    if variable is None:
        raise ModelFormatError("missing <Variable>", path=source, line=root.line, element="pomdpx",
                               expected="a <Variable> section")
    svs, ovs, avs = variable.findall("StateVar"), variable.findall("ObsVar"), variable.findall("ActionVar")
    if len(svs) > 1 or len(ovs) > 1:
        return _parse_factored(root, variable, gamma, source, sparse)
    for lst, tag, most in ((svs, "StateVar", 1), (ovs, "ObsVar", 1), (avs, "ActionVar", 1)):
        if len(lst) > most:
            raise ModelFormatError(f"{len(lst)} <{tag}> elements", path=source, line=lst[1].line, element=tag,
                                   expected=f"at most {most}")
        if tag != "ObsVar" and not lst:
            raise ModelFormatError(f"missing <{tag}>", path=source, line=variable.line, element="Variable",
                                   expected=f"one <{tag}>")
    sv, av = svs[0], avs[0]
    prev, curr = sv.attrs.get("vnamePrev"), sv.attrs.get("vnameCurr")
    if not prev or not curr:
        raise ModelFormatError("StateVar without vnamePrev/vnameCurr", path=source, line=sv.line,
                               element="StateVar", expected='vnamePrev="..." and vnameCurr="..."')
    fully = sv.attrs.get("fullyObs", "false").strip().lower() == "true"
    states, actions = _values(sv, "state", source), _values(av, "action", source)
    aname = av.attrs.get("vname", "action_agent")
    varmap = {prev: ("s", states), curr: ("s'", states), aname: ("a", actions)}
    obs = None
    if ovs:
        obs = _values(ovs[0], "obs", source)
        varmap[ovs[0].attrs.get("vname", "obs_sensor")] = ("z", obs)
    elif not fully:
        raise ModelFormatError("no <ObsVar> and the state is not fullyObs", path=source, line=variable.line,
                               element="Variable", expected='an <ObsVar>, or fullyObs="true" for an MDP')
    rnames = [r.attrs.get("vname", "") for r in variable.findall("RewardVar")]
    for rn in rnames:  # reward variables: the <Var> of a <Func>, never a parent
        varmap[rn] = ("r", None)
    S, A = states.size, actions.size
    sizes = {"a": A, "s": S, "s'": S, "z": obs.size if obs else 0}

    section = functools.partial(_section, root, source)

    b0 = np.zeros(S)
    ib = section("InitialStateBelief", required=False)
    if ib is not None:
        for arr, dims in _condprob(ib, "CondProb", (prev,), set(), varmap, source):
            b0 = _to_canonical(arr, dims, ["s"], sizes)
    else:
        b0 = np.full(S, 1.0 / S)
    T = np.zeros((A, S, S))
    for arr, dims in _condprob(section("StateTransitionFunction"), "CondProb", (curr,), {"a", "s"}, varmap, source):
        T = _to_canonical(arr, dims, ["a", "s", "s'"], sizes)
    O = None
    if obs is not None:
        oname = ovs[0].attrs.get("vname", "obs_sensor")
        for arr, dims in _condprob(section("ObsFunction"), "CondProb", (oname,), {"a", "s'"}, varmap, source):
            O = _to_canonical(arr, dims, ["a", "s'", "z"], sizes)
    R = np.zeros((A, S, S))
    rf = _reward_function(section, rnames, source)
    if rf is not None:
        for arr, dims in _condprob(rf, "Func", tuple(rnames), {"a", "s", "s'"}, varmap, source, prob=False):
            R = R + _to_canonical(arr, dims, ["a", "s", "s'"], sizes)
    name = Path(str(source)).stem if source and not str(source).startswith("<") else ""
    g = np.float64(gamma)
    if obs is None:
        return MDP(T=T, R=R, gamma=g, b0=b0, states=tuple(states.names), actions=tuple(actions.names), name=name)
    return POMDP(T=T, O=O, R=R, gamma=g, b0=b0, states=tuple(states.names), actions=tuple(actions.names),
                 observations=tuple(obs.names), name=name)


MAX_FLAT_ENTRIES = 2**28  # A * S * S of a factored model read flat (2 GiB of float64)


def _observe_fully(O, ssz, n_fully):
    """O over (action, state variables..., observation variables...) with one more axis per fully observed
    variable (the first ``n_fully``): a MOMDP observes their next values exactly."""
    ns = len(ssz)
    for i in range(n_fully):
        shape = [1] + [ssz[j] if j == i else 1 for j in range(ns)] + [1] * (O.ndim - 1 - ns) + [ssz[i]]
        O = O[..., None] * np.eye(ssz[i]).reshape(shape)
    return O


def _factored_names(svars, ovars):
    """Flat state names (values joined by ``_``, row-major) and observation names (the observation
    variables', then the fully observed state variables' values)."""
    import itertools

    fully = [v for v in svars if v[3]]
    states = tuple("_".join(c) for c in itertools.product(*[v[2].names for v in svars]))
    observations = tuple("_".join(c) for c in itertools.product(*([vals.names for _, vals in ovars]
                                                                  + [v[2].names for v in fully])))
    return states, observations


def _parse_factored(root: _Node, variable: _Node, gamma: float, source, sparse="auto") -> POMDP | MDP | SparsePOMDP:
    """Several ``<StateVar>``/``<ObsVar>``: the flat model over the product of the variables.

    Flat state: the product of the state variables, the fully observed ones (``fullyObs="true"``)
    first, each group in declaration order, row-major (the last variable fastest), so a SARSOP
    MOMDP ``.policy`` (``obsValue`` = the fully observed part) maps onto it. Names join the values
    with ``_``. Flat observation: the product of the ``<ObsVar>``s, then of the fully observed
    variables' next values (what a MOMDP observes). T multiplies one CPT per state variable
    (parents: the action, previous-slice variables, and current-slice ones), O one per observation
    variable (parents: the action, current-slice variables); rewards add their ``<Func>``s over
    the action, previous- and current-slice variables; b0 multiplies the initial CPTs.
    """
    svs, ovs, avs = variable.findall("StateVar"), variable.findall("ObsVar"), variable.findall("ActionVar")
    if len(avs) != 1:
        raise ModelFormatError(f"{len(avs)} <ActionVar> elements", path=source, line=variable.line,
                               element="Variable", expected="exactly one <ActionVar>")
    svars = []
    for sv in svs:
        prev, curr = sv.attrs.get("vnamePrev"), sv.attrs.get("vnameCurr")
        if not prev or not curr:
            raise ModelFormatError("StateVar without vnamePrev/vnameCurr", path=source, line=sv.line,
                                   element="StateVar", expected='vnamePrev="..." and vnameCurr="..."')
        fully = sv.attrs.get("fullyObs", "false").strip().lower() == "true"
        svars.append((prev, curr, _values(sv, "state", source), fully))
    svars = [v for v in svars if v[3]] + [v for v in svars if not v[3]]  # fully observed first
    av = avs[0]
    actions = _values(av, "action", source)
    aname = av.attrs.get("vname", "action_agent")
    varmap = {aname: (aname, actions)}
    for prev, curr, vals, _ in svars:
        varmap[prev] = (prev, vals)
        varmap[curr] = (curr, vals)
    ovars = [(o.attrs.get("vname", f"obs{i}"), _values(o, "obs", source)) for i, o in enumerate(ovs)]
    for name, vals in ovars:
        varmap[name] = (name, vals)
    rnames = [r.attrs.get("vname", "") for r in variable.findall("RewardVar")]
    for rn in rnames:
        varmap[rn] = ("r", None)
    prevs, currs = [v[0] for v in svars], [v[1] for v in svars]
    ssz = [v[2].size for v in svars]
    S, A = int(np.prod(ssz)), actions.size
    sizes = {k: v[1].size for k, v in varmap.items() if v[1] is not None}
    if sparse is True or (sparse == "auto" and A * S * S > MAX_FLAT_ENTRIES):
        return _factored_sparse(root, variable, gamma, source, svars, ovars, aname, actions, varmap, sizes, rnames)
    if A * S * S > MAX_FLAT_ENTRIES:
        raise ModelFormatError(f"factored model with {S} states: the flat T would hold {A * S * S:.3g} numbers",
                               path=source, line=variable.line, element="Variable",
                               expected=f"at most {MAX_FLAT_ENTRIES:.3g} (A * S * S) to read it flat")

    section = functools.partial(_section, root, source)

    def product(section_node, targets, allowed, canon):
        out, seen = np.ones([sizes[d] for d in canon]), set()
        for arr, dims in _condprob(section_node, "CondProb", tuple(targets), set(allowed), varmap, source):
            seen.add(dims[-1])
            out = out * _to_canonical(arr, dims, canon, sizes)
        missing = [t for t in targets if t not in seen]
        if missing:
            raise ModelFormatError(f"no <CondProb> for {' '.join(missing)}", path=source, line=section_node.line,
                                   element=section_node.tag, expected="one <CondProb> per variable")
        return out

    ib = section("InitialStateBelief", required=False)
    b0 = (product(ib, prevs, prevs, prevs).reshape(S) if ib is not None else np.full(S, 1.0 / S))
    T = product(section("StateTransitionFunction"), currs, [aname] + prevs + currs,
                [aname] + prevs + currs).reshape(A, S, S)
    fully = [v for v in svars if v[3]]
    zsz = [vals.size for _, vals in ovars] + [v[2].size for v in fully]
    if ovars:
        onames = [n for n, _ in ovars]
        O = product(section("ObsFunction"), onames, [aname] + currs, [aname] + currs + onames)
    else:
        O = np.ones([A] + ssz)
    O = _observe_fully(O, ssz, len(fully))
    Z = int(np.prod(zsz)) if zsz else 0
    R = np.zeros((A, S, S))
    rf = _reward_function(section, rnames, source)
    if rf is not None:
        canon = [aname] + prevs + currs
        for arr, dims in _condprob(rf, "Func", tuple(rnames), set(canon), varmap, source, prob=False):
            R = R + _to_canonical(arr, dims, canon, sizes).reshape(A, S, S)
    states, observations = _factored_names(svars, ovars)
    name = Path(str(source)).stem if source and not str(source).startswith("<") else ""
    if not ovars and all(v[3] for v in svars):
        return MDP(T=T, R=R, gamma=np.float64(gamma), b0=b0, states=states, actions=tuple(actions.names), name=name)
    return POMDP(T=T, O=O.reshape(A, S, Z), R=R, gamma=np.float64(gamma), b0=b0, states=states,
                 actions=tuple(actions.names), observations=observations, name=name)


def _factored_sparse(root, variable, gamma, source, svars, ovars, aname, actions, varmap, sizes, rnames):
    """The factored model as a ``SparsePOMDP``, in ``_parse_factored``'s state and observation order: each
    state variable's CPT over (action, previous slice) -> its next value (A, S, v_i, at most A * S * max v_i
    numbers), the successor lists their products (k = the product of the variables' most non-zeros);
    O as in the flat reader; rewards summed per (a, s) over the successor lists."""
    section = functools.partial(_section, root, source)
    prevs, currs = [v[0] for v in svars], [v[1] for v in svars]
    ssz = [v[2].size for v in svars]
    S, A = int(np.prod(ssz)), actions.size
    canon_prev = [aname] + prevs
    tsec = section("StateTransitionFunction")
    cpts = {}
    for arr, dims in _condprob(tsec, "CondProb", tuple(currs), set([aname] + prevs + currs), varmap, source):
        var, within = dims[-1], [d for d in dims[:-1] if d in currs]
        if within:
            raise ModelFormatError(f"<CondProb> of {var} has current-slice parents {' '.join(within)}",
                                   path=source, line=tsec.line, element="StateTransitionFunction",
                                   expected=f"parents among the action and previous slice to read {S} states "
                                            "as successor lists (the flat T is too large)")
        cpt = _to_canonical(arr, dims, canon_prev + [var], sizes).reshape(A, S, sizes[var])
        cpts[var] = cpt * cpts[var] if var in cpts else cpt
    missing = [c for c in currs if c not in cpts]
    if missing:
        raise ModelFormatError(f"no <CondProb> for {' '.join(missing)}", path=source, line=tsec.line,
                               element=tsec.tag, expected="one <CondProb> per variable")
    idx, val = np.zeros((A, S, 1), np.int64), np.ones((A, S, 1))
    for curr in currs:  # mixed radix, the first variable most significant (the flat reader's order)
        cpt = cpts.pop(curr)
        k = max(1, int((cpt != 0).sum(-1).max()))
        order = np.argsort(cpt == 0, axis=-1, kind="stable")[..., :k]
        idx = (idx[..., :, None] * cpt.shape[-1] + order[..., None, :]).reshape(A, S, -1)
        val = (val[..., :, None] * np.take_along_axis(cpt, order, axis=-1)[..., None, :]).reshape(A, S, -1)
    ib = section("InitialStateBelief", required=False)
    if ib is not None:
        b0 = np.ones(ssz)
        for arr, dims in _condprob(ib, "CondProb", tuple(prevs), set(prevs), varmap, source):
            b0 = b0 * _to_canonical(arr, dims, prevs, sizes)
        b0 = b0.reshape(S)
    else:
        b0 = np.full(S, 1.0 / S)
    fully = [v for v in svars if v[3]]
    if not ovars and len(fully) == len(svars):
        raise ModelFormatError(f"a fully observed factored model (an MDP) with {S} states", path=source,
                               line=variable.line, element="Variable", expected="an MDP small enough to read flat")
    onames = [n for n, _ in ovars]
    O = np.ones([A] + ssz + [1])
    if ovars:
        O = np.ones([sizes[d] for d in [aname] + currs + onames])
        osec = section("ObsFunction")
        for arr, dims in _condprob(osec, "CondProb", tuple(onames), set([aname] + currs), varmap, source):
            O = O * _to_canonical(arr, dims, [aname] + currs + onames, sizes)
    O = _observe_fully(O, ssz, len(fully))
    O = O.reshape(A, S, -1)
    r = np.zeros((A, S))
    rf = _reward_function(section, rnames, source)
    if rf is not None:
        prev_vals = np.unravel_index(np.arange(S), ssz)  # per variable (S,)
        curr_vals = np.unravel_index(idx, ssz)  # per variable (A, S, k)
        for arr, dims in _condprob(rf, "Func", tuple(rnames), set([aname] + prevs + currs), varmap, source,
                                   prob=False):
            ind = [np.arange(A)[:, None, None] if d == aname else prev_vals[prevs.index(d)][None, :, None]
                   if d in prevs else curr_vals[currs.index(d)] for d in dims]
            r = r + np.sum(val * arr[tuple(ind)], axis=-1)  # expected over the successors
    states, observations = _factored_names(svars, ovars)
    name = Path(str(source)).stem if source and not str(source).startswith("<") else ""
    return SparsePOMDP(succ_idx=idx.astype(np.int32), succ_val=val, O=O, r=r, gamma=np.float64(gamma), b0=b0,
                       states=states, actions=tuple(actions.names), observations=observations, name=name)


def read_pomdpx(path, *, normalise: bool = True, atol: float = DEFAULT_ATOL,
                sparse="auto") -> POMDP | MDP | SparsePOMDP:
    """Read and validate a POMDPX file (see ``io.load_model`` for normalise/atol; ``parse_pomdpx`` for sparse).
    A ``SparsePOMDP`` is validated as read (rows are not rescaled)."""
    data = Path(path).read_bytes()
    model = parse_pomdpx(data, str(path), sparse=sparse)
    if isinstance(model, SparsePOMDP):
        check(model, atol, source=str(path))
        f32 = float32_problems(model)
        if f32:
            raise ModelError(f32, str(path))
        return model
    return finish(model, str(path), normalise=normalise, atol=atol)


# --------------------------------------------------------------------------- writer


def _check_names(names, kind):
    for n in names:
        if not n or re.search(r"\s", n) or n in ("*", "-", "null", "identity", "uniform") or any(c in n for c in "<>&"):
            raise ValueError(f"POMDPX export: {kind} name {n!r} cannot be written (no whitespace, '*', '-', '<', '>', '&')")


def _value_xml(names, kind, indent="") -> str:
    default = [f"{_PREFIX[kind]}{i}" for i in range(len(names))]
    if list(names) == default:
        return f"<NumValues>{len(names)}</NumValues>"
    return "<ValueEnum>" + " ".join(names) + "</ValueEnum>"


def _row(xs) -> str:
    return " ".join(_num(x) for x in xs)


def write_pomdpx(model: POMDP | MDP, path=None) -> str:
    """POMDPX text of an unbatched model (exact round-trip); written to ``path`` if given."""
    m = model.as_numpy()
    if m.batch_shape:
        raise ValueError(f"POMDPX export: model has batch shape {m.batch_shape}; export one model at a time")
    is_pomdp = isinstance(m, POMDP)
    S, A = m.n_states, m.n_actions
    states = tuple(m.states) if len(m.states) == S else tuple(f"s{i}" for i in range(S))
    actions = tuple(m.actions) if len(m.actions) == A else tuple(f"a{i}" for i in range(A))
    _check_names(states, "state")
    _check_names(actions, "action")
    out = ["<?xml version='1.0' encoding='UTF-8'?>",
           "<pomdpx version='0.1' id='fabric_jax' xmlns:xsi='http://www.w3.org/2001/XMLSchema-instance'"
           " xsi:noNamespaceSchemaLocation='pomdpx.xsd'>",
           f"<Description>{(m.name or 'model').replace('&', 'and').replace('<', '').replace('>', '')}"
           " (written by fabric_jax)</Description>",
           f"<Discount>{_num(m.gamma)}</Discount>",
           "<Variable>",
           f'<StateVar vnamePrev="state_0" vnameCurr="state_1" fullyObs="{"false" if is_pomdp else "true"}">',
           _value_xml(states, "state"),
           "</StateVar>"]
    if is_pomdp:
        Z = m.n_obs
        obs = tuple(m.observations) if len(m.observations) == Z else tuple(f"o{i}" for i in range(Z))
        _check_names(obs, "observation")
        out += ['<ObsVar vname="obs_sensor">', _value_xml(obs, "obs"), "</ObsVar>"]
    out += ['<ActionVar vname="action_agent">', _value_xml(actions, "action"), "</ActionVar>",
            '<RewardVar vname="reward_agent"/>', "</Variable>",
            "<InitialStateBelief>", "<CondProb>", "<Var>state_0</Var>", "<Parent>null</Parent>",
            '<Parameter type="TBL">', "<Entry>", "<Instance>-</Instance>",
            f"<ProbTable>{_row(m.b0)}</ProbTable>", "</Entry>", "</Parameter>", "</CondProb>",
            "</InitialStateBelief>"]

    def cond(var, parents, table):
        lines = ["<CondProb>", f"<Var>{var}</Var>", f"<Parent>{parents}</Parent>", '<Parameter type="TBL">']
        for a in range(A):
            body = "\n".join(_row(r) for r in table[a])
            lines += ["<Entry>", f"<Instance>{actions[a]} - -</Instance>", f"<ProbTable>\n{body}\n</ProbTable>",
                      "</Entry>"]
        return lines + ["</Parameter>", "</CondProb>"]

    out += ["<StateTransitionFunction>"] + cond("state_1", "action_agent state_0", m.T) + ["</StateTransitionFunction>"]
    if is_pomdp:
        out += ["<ObsFunction>"] + cond("obs_sensor", "action_agent state_1", m.O) + ["</ObsFunction>"]
    R = m.R
    out += ["<RewardFunction>", "<Func>", "<Var>reward_agent</Var>"]
    if np.array_equal(R, np.broadcast_to(R[:, :1, :], R.shape)):
        out += ["<Parent>action_agent state_1</Parent>", '<Parameter type="TBL">']
        entries = [(f"{actions[a]} -", _row(R[a, 0])) for a in range(A)]
    elif np.array_equal(R, np.broadcast_to(R[:, :, :1], R.shape)):
        out += ["<Parent>action_agent state_0</Parent>", '<Parameter type="TBL">']
        entries = [(f"{actions[a]} -", _row(R[a, :, 0])) for a in range(A)]
    else:
        out += ["<Parent>action_agent state_0 state_1</Parent>", '<Parameter type="TBL">']
        entries = [(f"{actions[a]} - -", "\n" + "\n".join(_row(r) for r in R[a]) + "\n") for a in range(A)]
    for inst, vals in entries:
        out += ["<Entry>", f"<Instance>{inst}</Instance>", f"<ValueTable>{vals}</ValueTable>", "</Entry>"]
    out += ["</Parameter>", "</Func>", "</RewardFunction>", "</pomdpx>", ""]
    text = "\n".join(out)
    if path is not None:
        _write_text(text, path)
    return text
