"""The JSON-lines input protocol: parse and validate one line, or say exactly what is wrong.

Input, one JSON object per line::

    {"t": 12.5, "obs": [true, false, false, false, false, false, false, false, false]}
    {"t": 13.0, "event": "task_start"}          # "obs" is optional with an event
    {"t": 13.1, "obs": [...], "moving": true}   # optional: the robot reports its motion state

- ``t``: seconds (any epoch), a finite number, never smaller than the last accepted ``t``;
- ``obs``: exactly n booleans (JSON true/false), in the export's ``observables`` order;
- ``event``: ``"task_start"`` or ``"task_end"`` (with obs: task_start applies first, task_end last);
- ``moving``: boolean; no other field is accepted. Blank lines are ignored.

Any line is answered, never fatal: integers of any size, deep nesting and lines longer than
``MAX_LINE`` characters are refused with a message. ``read_lines`` splits a byte stream into
lines without ever holding more than ``MAX_LINE_BYTES`` of one line: a longer line is cut
there (answered as ``LineTooLong``) and the rest of it, up to its newline, is skipped.
"""

from __future__ import annotations

import dataclasses
import json
import math

__all__ = ["Message", "InputError", "LineTooLong", "parse_line", "read_lines", "FIELDS", "EVENTS", "MAX_LINE",
           "MAX_LINE_BYTES"]

FIELDS = ("t", "obs", "event", "moving")
EVENTS = ("task_start", "task_end")
MAX_LINE = 65536  # characters
MAX_LINE_BYTES = 4 * MAX_LINE  # a UTF-8 character has at most 4 bytes: a longer line is too long in characters too


class InputError(ValueError):
    """A line the runtime refuses; the message says what was wrong."""


@dataclasses.dataclass(frozen=True)
class LineTooLong:
    """Stands for a line cut by ``read_lines``: ``n_bytes`` were read of it before the cut."""

    n_bytes: int


@dataclasses.dataclass(frozen=True)
class Message:
    t: float
    obs: tuple[bool, ...] | None = None
    event: str | None = None
    moving: bool | None = None


def _short(v) -> str:
    try:
        s = json.dumps(v) if not isinstance(v, str) else repr(v)
    except (ValueError, RecursionError):  # an integer too long to print, or deep nesting
        s = f"a {type(v).__name__}"
    return s if len(s) <= 40 else s[:37] + "..."


def _seconds(t) -> float | None:
    """t as a finite float, or None (bools, non-numbers, NaN/inf, integers beyond float range)."""
    if isinstance(t, bool) or not isinstance(t, (int, float)):
        return None
    try:
        t = float(t)
    except OverflowError:
        return None
    return t if math.isfinite(t) else None


def parse_line(line: str | bytes, n_obs: int, last_t: float | None = None) -> Message | None:
    """A ``Message``, None for a blank line, or ``InputError``. Pure: changes nothing."""
    if isinstance(line, LineTooLong):
        raise InputError(f"line has more than {MAX_LINE} characters (cut after {line.n_bytes} bytes, "
                         f"the rest skipped up to its newline)")
    if isinstance(line, (bytearray, memoryview)):
        line = bytes(line)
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
    except json.JSONDecodeError as e:
        raise InputError(f"not JSON: {e.msg} at column {e.colno}") from None
    except RecursionError:
        raise InputError("not JSON the runtime reads: nested too deeply") from None
    except ValueError as e:  # e.g. an integer of more than 4300 digits
        raise InputError(f"not JSON the runtime reads: {str(e).split(';')[0]}") from None
    if not isinstance(d, dict):
        raise InputError(f"expected a JSON object, got {type(d).__name__}")
    unknown = [k for k in d if k not in FIELDS]
    if unknown:
        more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
        raise InputError(f"unknown field(s) {', '.join(map(_short, unknown[:5]))}{more}; allowed: {', '.join(FIELDS)}")
    if "t" not in d:
        raise InputError("missing field 't' (timestamp in seconds)")
    t = _seconds(d["t"])
    if t is None:
        raise InputError(f"field 't' is {_short(d['t'])}, expected a finite number of seconds")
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


def read_lines(read, max_bytes: int = MAX_LINE_BYTES):
    """Yield the lines (bytes, newline stripped) of a byte stream; ``read()`` returns the next chunk, b"" at the end.

    A line longer than ``max_bytes`` yields one ``LineTooLong`` as soon as it passes the limit
    and its remainder is discarded as it arrives, so memory stays below max_bytes + one chunk.
    A last line without a newline is yielded at the end of the stream.
    """
    buf = bytearray()
    skipping = False
    while True:
        chunk = read()
        if not chunk:
            break
        start = 0
        while True:
            nl = chunk.find(b"\n", start)
            piece = chunk[start:] if nl < 0 else chunk[start:nl]
            if skipping:
                pass
            elif len(buf) + len(piece) > max_bytes:
                yield LineTooLong(len(buf) + len(piece))
                buf.clear()
                skipping = True
            else:
                buf += piece
            if nl < 0:
                break
            if not skipping:
                yield bytes(buf)
            buf.clear()
            skipping = False
            start = nl + 1
    if buf and not skipping:
        yield bytes(buf)
