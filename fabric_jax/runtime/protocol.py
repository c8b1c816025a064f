"""The JSON-lines input protocol: parse and validate one line, or say exactly what is wrong.

Input, one JSON object per line::

    {"t": 12.5, "obs": [true, false, false, false, false, false, false, false, false]}
    {"t": 13.0, "event": "task_start"}          # "obs" is optional with an event
    {"t": 13.1, "obs": [...], "moving": true}   # optional: the robot reports its motion state

- ``t``: seconds (any epoch), a finite number, never smaller than the last accepted ``t``;
- ``obs``: exactly n booleans (JSON true/false), in the export's ``observables`` order;
- ``event``: ``"task_start"`` or ``"task_end"`` (with obs: task_start applies first, task_end last);
- ``moving``: boolean; no other field is accepted. Blank lines are ignored.
"""

from __future__ import annotations

import dataclasses
import json
import math

__all__ = ["Message", "InputError", "parse_line", "FIELDS", "EVENTS", "MAX_LINE"]

FIELDS = ("t", "obs", "event", "moving")
EVENTS = ("task_start", "task_end")
MAX_LINE = 65536


class InputError(ValueError):
    """A line the runtime refuses; the message says what was wrong."""


@dataclasses.dataclass(frozen=True)
class Message:
    t: float
    obs: tuple[bool, ...] | None = None
    event: str | None = None
    moving: bool | None = None


def _short(v) -> str:
    s = json.dumps(v) if not isinstance(v, str) else repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def parse_line(line: str | bytes, n_obs: int, last_t: float | None = None) -> Message | None:
    """A ``Message``, None for a blank line, or ``InputError``. Pure: changes nothing."""
    if isinstance(line, bytes):
        try:
            line = line.decode("utf-8")
        except UnicodeDecodeError as e:
            raise InputError(f"line is not UTF-8 ({e})") from None
    if len(line) > MAX_LINE:
        raise InputError(f"line has {len(line)} characters, more than {MAX_LINE}")
    if not line.strip():
        return None
    try:
        d = json.loads(line)
    except (json.JSONDecodeError, RecursionError) as e:
        raise InputError(f"not JSON: {e.msg if hasattr(e, 'msg') else e} at column {getattr(e, 'colno', '?')}") from None
    if not isinstance(d, dict):
        raise InputError(f"expected a JSON object, got {type(d).__name__}")
    unknown = [k for k in d if k not in FIELDS]
    if unknown:
        raise InputError(f"unknown field(s) {', '.join(map(repr, unknown))}; allowed: {', '.join(FIELDS)}")
    if "t" not in d:
        raise InputError("missing field 't' (timestamp in seconds)")
    t = d["t"]
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
        raise InputError(f"field 't' is {_short(t)}, expected a finite number of seconds")
    t = float(t)
    if last_t is not None and t < last_t:
        raise InputError(f"timestamp goes backwards: t={t:g} is before the last accepted t={last_t:g}")
    event = d.get("event")
    if event is not None and event not in EVENTS:
        raise InputError(f"field 'event' is {_short(event)}, expected one of {', '.join(EVENTS)}")
    moving = d.get("moving")
    if moving is not None and not isinstance(moving, bool):
        raise InputError(f"field 'moving' is {_short(moving)}, expected true or false")
    obs = d.get("obs")
    if obs is None:
        if event is None:
            raise InputError("missing field 'obs' (a list of booleans); only an event line may omit it")
    else:
        if not isinstance(obs, list):
            raise InputError(f"field 'obs' is {_short(obs)}, expected a list of {n_obs} booleans")
        if len(obs) != n_obs:
            raise InputError(f"field 'obs' has {len(obs)} values, expected {n_obs}")
        for i, x in enumerate(obs):
            if not isinstance(x, bool):
                raise InputError(f"obs[{i}] is {_short(x)}, expected true or false")
        obs = tuple(obs)
    return Message(t, obs, event, moving)
