"""The product's own base models: the A-POMDPs and the reactive MDP, shipped as JSON data.

- ``user_study_apomdp()`` -- the default base model: the A-POMDP of the physical
  user study (12 states incl. HumanDoingOk, 5 actions, 14 observation classes
  ``o0..o13``, discount 0.98).
- ``simulation_apomdp()`` -- the A-POMDP of the simulation study (11 states,
  NoNeedHelp instead of NotWantHelp, 5 actions, 12 observation classes).
- ``reactive_mdp(study)`` -- the reactive baseline, an MDP (6 states:
  TaskHuman, GlobalSuccess, HumanNeedsHelp, WarningReceived, TaskRobot,
  GlobalFail; 3 actions: idle, grasp, cancel). The simulation and user-study
  reference files hold the same numbers, so both ``study`` values give it.
- ``base_apomdp(name)`` -- ``"user_study"`` (default) or ``"simulation"``.

The numbers were transcribed once from the reference POMDPX files by
``tools/transcribe_models.py`` into ``fabric_jax/models/data/*.json`` (schema in
``fabric_jax/models/data/README.md``); loading reads only the package data.
Every call returns fresh float64 numpy arrays (callers may modify them).
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from .io import ModelFormatError
from .pomdp import MDP, POMDP, check

__all__ = [
    "BUILTIN_MODELS",
    "SCHEMA",
    "builtin_model",
    "user_study_apomdp",
    "simulation_apomdp",
    "reactive_mdp",
    "base_apomdp",
    "model_from_dict",
    "model_to_dict",
    "read_model_json",
    "write_model_json",
]

SCHEMA = "fabric_jax.model/1"

#: built-in name -> data file
BUILTIN_MODELS = {
    "user_study_apomdp": "user_study_apomdp.json",
    "simulation_apomdp": "simulation_apomdp.json",
    "reactive_mdp": "reactive_mdp.json",
}


# --------------------------------------------------------------------------- schema <-> model


def model_to_dict(model: POMDP | MDP, *, source: str = "", description: str = "") -> dict:
    """The JSON-schema dict of an unbatched model (see data/README.md). Exact: floats keep repr precision."""
    m = model.as_numpy()
    is_pomdp = isinstance(m, POMDP)
    S, A = m.n_states, m.n_actions
    states = list(m.states) if len(m.states) == S else [f"s{i}" for i in range(S)]
    actions = list(m.actions) if len(m.actions) == A else [f"a{i}" for i in range(A)]
    d = {"schema": SCHEMA, "name": m.name, "kind": "pomdp" if is_pomdp else "mdp"}
    if description:
        d["description"] = description
    if source:
        d["source"] = source
    d.update({"discount": float(m.gamma), "states": states, "actions": actions})
    if is_pomdp:
        Z = m.n_obs
        d["observations"] = list(m.observations) if len(m.observations) == Z else [f"o{i}" for i in range(Z)]
    d["initial_belief"] = [float(x) for x in m.b0]
    d["transitions"] = {a: {s: [float(x) for x in m.T[i, j]] for j, s in enumerate(states)}
                        for i, a in enumerate(actions)}
    if is_pomdp:
        d["observation_probs"] = {a: {s: [float(x) for x in m.O[i, j]] for j, s in enumerate(states)}
                                  for i, a in enumerate(actions)}
    R = m.R
    if np.array_equal(R, np.broadcast_to(R[:, :1, :], R.shape)):
        d["reward_on"] = "action,next_state"
        d["rewards"] = {a: {s: float(R[i, 0, j]) for j, s in enumerate(states) if R[i, 0, j] != 0}
                        for i, a in enumerate(actions)}
    else:
        d["reward_on"] = "action,state,next_state"
        d["rewards"] = {a: {s: {t: float(R[i, j, k]) for k, t in enumerate(states) if R[i, j, k] != 0}
                            for j, s in enumerate(states)} for i, a in enumerate(actions)}
    return d


def _bad(source, field, what, expected):
    return ModelFormatError(what, path=source, element=field, expected=expected)


def _table(d, field, outer, inner, width, source):
    """Array (len(outer), len(inner), width) from {outer: {inner: [width numbers]}}; all keys required."""
    tab = d.get(field)
    if not isinstance(tab, dict) or set(tab) != set(outer):
        got = sorted(tab) if isinstance(tab, dict) else type(tab).__name__
        raise _bad(source, field, f"keys {got}", f"one entry per action: {outer}")
    arr = np.zeros((len(outer), len(inner), width))
    for i, a in enumerate(outer):
        rows = tab[a]
        if not isinstance(rows, dict) or set(rows) != set(inner):
            got = sorted(rows) if isinstance(rows, dict) else type(rows).__name__
            raise _bad(source, f"{field}.{a}", f"keys {got}", f"one row per state: {inner}")
        for j, s in enumerate(inner):
            row = rows[s]
            if not isinstance(row, list) or len(row) != width or not all(isinstance(x, (int, float)) for x in row):
                raise _bad(source, f"{field}.{a}.{s}", f"row {row!r}"[:80], f"a list of {width} numbers")
            arr[i, j] = row
    return arr


def model_from_dict(d: dict, source: str = "<dict>") -> POMDP | MDP:
    """Build and validate a model from the JSON-schema dict (errors name the field)."""
    if d.get("schema") != SCHEMA:
        raise _bad(source, "schema", f"schema {d.get('schema')!r}", repr(SCHEMA))
    kind = d.get("kind")
    if kind not in ("pomdp", "mdp"):
        raise _bad(source, "kind", f"kind {kind!r}", "'pomdp' or 'mdp'")
    for f in ("states", "actions") + (("observations",) if kind == "pomdp" else ()):
        v = d.get(f)
        if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v) or len(set(v)) != len(v):
            raise _bad(source, f, f"value {v!r}"[:80], "a non-empty list of distinct names")
    states, actions = d["states"], d["actions"]
    S = len(states)
    b0 = d.get("initial_belief")
    if not isinstance(b0, list) or len(b0) != S:
        raise _bad(source, "initial_belief", f"value {b0!r}"[:80], f"a list of {S} numbers")
    T = _table(d, "transitions", actions, states, S, source)
    R = np.zeros_like(T)
    on = d.get("reward_on")
    rewards = d.get("rewards", {})
    if not isinstance(rewards, dict) or not set(rewards) <= set(actions):
        raise _bad(source, "rewards", f"keys {sorted(rewards) if isinstance(rewards, dict) else rewards!r}",
                   f"a dict keyed by actions {actions}")
    for a, per in rewards.items():
        i = actions.index(a)
        for s, v in per.items():
            if s not in states:
                raise _bad(source, f"rewards.{a}", f"unknown state {s!r}", f"one of {states}")
            if on == "action,next_state":
                R[i, :, states.index(s)] = float(v)
            elif on == "action,state,next_state":
                for t, w in v.items():
                    if t not in states:
                        raise _bad(source, f"rewards.{a}.{s}", f"unknown state {t!r}", f"one of {states}")
                    R[i, states.index(s), states.index(t)] = float(w)
            else:
                raise _bad(source, "reward_on", f"value {on!r}", "'action,next_state' or 'action,state,next_state'")
    disc = d.get("discount")
    if not isinstance(disc, (int, float)) or isinstance(disc, bool):
        raise _bad(source, "discount", f"value {disc!r}", "a number in (0, 1]")
    common = dict(T=T, R=R, gamma=np.float64(disc), b0=np.asarray(b0, np.float64),
                  states=tuple(states), actions=tuple(actions), name=str(d.get("name", "")))
    if kind == "pomdp":
        O = _table(d, "observation_probs", actions, states, len(d["observations"]), source)
        model = POMDP(O=O, observations=tuple(d["observations"]), **common)
    else:
        model = MDP(**common)
    return check(model, source=source)


def read_model_json(path) -> POMDP | MDP:
    """Read a model file in the fabric_jax JSON schema."""
    path = Path(path)
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ModelFormatError(f"JSON is not well-formed: {e.msg}", path=path, line=e.lineno,
                               expected="a JSON object") from None
    return model_from_dict(d, str(path))


def write_model_json(model: POMDP | MDP, path=None, **meta) -> str:
    """JSON text of ``model`` in the schema (one row list per line); written to ``path`` if given."""
    d = model_to_dict(model, **meta)
    text = _dump(d)
    if path is not None:
        from .io import _write_text

        _write_text(text, path)
    return text


def _dump(d: dict) -> str:
    """Readable JSON: nested dicts indented, each numeric row on one line."""

    def enc(x, ind):
        pad = "  " * ind
        if isinstance(x, dict):
            if not x:
                return "{}"
            items = [f"{pad}  {json.dumps(k)}: {enc(v, ind + 1)}" for k, v in x.items()]
            return "{\n" + ",\n".join(items) + f"\n{pad}}}"
        return json.dumps(x)

    return enc(d, 0) + "\n"


# --------------------------------------------------------------------------- built-ins


@lru_cache(maxsize=None)
def _builtin_dict(name: str) -> dict:
    if name not in BUILTIN_MODELS:
        raise KeyError(f"unknown built-in model {name!r}; known: {', '.join(BUILTIN_MODELS)}")
    ref = resources.files("fabric_jax.models").joinpath("data", BUILTIN_MODELS[name])
    return json.loads(ref.read_text(encoding="utf-8"))


def builtin_model(name: str) -> POMDP | MDP:
    """A built-in model by name (see ``BUILTIN_MODELS``), validated, fresh float64 arrays."""
    return model_from_dict(_builtin_dict(name), f"fabric_jax/models/data/{BUILTIN_MODELS[name]}")


def user_study_apomdp() -> POMDP:
    """The user-study A-POMDP (12 states, 5 actions, 14 observation classes); the default base model."""
    return builtin_model("user_study_apomdp")


def simulation_apomdp() -> POMDP:
    """The simulation-study A-POMDP (11 states, 5 actions, 12 observation classes)."""
    return builtin_model("simulation_apomdp")


def reactive_mdp(study: str = "user_study") -> MDP:
    """The reactive baseline MDP (6 states, 3 actions). ``study``: 'user_study' or 'simulation' (same numbers)."""
    if study not in ("user_study", "simulation"):
        raise ValueError(f"reactive_mdp: unknown study {study!r} (expected 'user_study' or 'simulation')")
    return builtin_model("reactive_mdp")


def base_apomdp(name: str = "user_study") -> POMDP:
    """The base A-POMDP: 'user_study' (default, 12 states) or 'simulation' (11 states)."""
    if name == "user_study":
        return user_study_apomdp()
    if name == "simulation":
        return simulation_apomdp()
    raise ValueError(f"base_apomdp: unknown name {name!r} (expected 'user_study' or 'simulation')")
