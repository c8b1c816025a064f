"""MCAP recordings -> step tables (the schema of ``fabric_jax.learning.data``).

Runtime recordings (``fabric_jax.runtime.recorder``): the ``/fabric/decisions`` channel has
one JSON message per decision with ``task``, ``step``, ``obs`` (the 9 observables),
``obs_class`` and the ``action`` chosen. The runtime updates its belief with (the previous
action, this observation), the first previous action of a task being ``idle``; so row k
of a task's sequence is ``action`` = the action of decision k - 1 (``idle`` for k = 0) and
``observation`` = the ``obs_class`` of decision k. The robot's last action of a task has no
observation after it and is not a row. Extra columns: ``code9`` (the observables packed,
bit i = observable i), ``t`` (s) and ``message`` (the message's index on the channel).
The runtime does not know the true state, so these tables have no ``state`` column
(unsupervised fitting only).

Simulator recordings (``fabric_jax.sim.recording.record_rollout``, ``/sim/pair<p>/...``
channels): ``fabric_jax.sim.recording.read_recording`` joins them back into the rollout step
table (pair, task, subtask, step, robot_action, obs_class, true_state, code9, ...), which has
the true states (supervised fitting works on it).

Errors name the file and the message index.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from fabric_jax.vocab import N_OBSERVABLES

__all__ = ["table_from_mcap", "runtime_table", "DECISIONS_TOPIC"]

DECISIONS_TOPIC = "/fabric/decisions"


def _topics(path: Path) -> set[str]:
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception as e:  # the mcap library raises several kinds for a bad file
        raise ValueError(f"{path}: not a readable MCAP file ({type(e).__name__}: {e})") from None
    if summary is None:
        return _topics_by_scan(path)
    return {c.topic for c in summary.channels.values()}


def _topics_by_scan(path: Path) -> set[str]:
    from mcap.reader import make_reader

    topics = set()
    try:
        with open(path, "rb") as f:
            for _s, ch, _m in make_reader(f).iter_messages():
                topics.add(ch.topic)
    except Exception as e:
        raise ValueError(f"{path}: not a readable MCAP file ({type(e).__name__}: {e})") from None
    return topics


def _messages(path: Path, topic: str):
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            for i, (_s, _c, msg) in enumerate(make_reader(f).iter_messages(topics=[topic], log_time_order=True)):
                yield i, msg
    except Exception as e:
        raise ValueError(f"{path}: cannot read the MCAP messages on {topic} ({type(e).__name__}: {e})") from None


def runtime_table(path) -> pd.DataFrame:
    """The step table of a runtime recording's ``/fabric/decisions`` channel (see the module doc)."""
    path = Path(path)
    recs = []
    for i, msg in _messages(path, DECISIONS_TOPIC):
        where = f"{path}: {DECISIONS_TOPIC} message {i}"
        try:
            d = json.loads(msg.data.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError) as e:  # ValueError: also integers of 4300+ digits
            raise ValueError(f"{where}: not a JSON object ({type(e).__name__}: {str(e)[:200]})") from None
        if not isinstance(d, dict):
            raise ValueError(f"{where}: not a JSON object")
        missing = [k for k in ("task", "step", "action", "obs_class") if k not in d]
        if missing:
            raise ValueError(f"{where}: missing field(s) {', '.join(missing)}")
        if not isinstance(d["action"], str) or not d["action"]:
            raise ValueError(f"{where}: action {d['action']!r} is not an action name")
        for k in ("task", "step", "obs_class"):
            if not isinstance(d[k], int) or isinstance(d[k], bool):
                raise ValueError(f"{where}: {k} {d[k]!r} is not an integer")
        obs = d.get("obs")
        code = -1
        if obs is not None:
            if not isinstance(obs, list) or len(obs) != N_OBSERVABLES:
                n = len(obs) if isinstance(obs, list) else type(obs).__name__
                raise ValueError(f"{where}: obs has {n} values (expected {N_OBSERVABLES} observables)")
            code = int(sum(int(bool(b)) << k for k, b in enumerate(obs)))
        t = d.get("t")
        if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float))):
            raise ValueError(f"{where}: t {t!r:.60} is not a number of seconds")
        try:
            t = np.nan if t is None else float(t)
        except OverflowError:  # an integer beyond float range
            raise ValueError(f"{where}: t {str(t)[:40]}... is out of range") from None
        recs.append((i, d["task"], d["step"], d["action"], d["obs_class"], code, t))
    if not recs:
        raise ValueError(f"{path}: no decision messages on {DECISIONS_TOPIC} (empty recording)")
    rows = []
    by_task: dict[int, list] = {}
    for r in recs:
        by_task.setdefault(r[1], []).append(r)
    for task, rs in by_task.items():
        rs.sort(key=lambda r: r[2])
        for k, (i, _task, step, _a, z, code, t) in enumerate(rs):
            if k and step == rs[k - 1][2]:
                raise ValueError(f"{path}: {DECISIONS_TOPIC} message {i}: task {task} repeats step {step}")
            prev = "idle" if k == 0 else rs[k - 1][3]
            rows.append(dict(sequence=int(task), task=int(task), step=int(step), action=prev, observation=int(z), code9=int(code),
                             robot_action=prev, t=t, message=int(i)))
    return pd.DataFrame(rows)


def table_from_mcap(path) -> pd.DataFrame:
    """A step table from an MCAP recording of the runtime or of the simulator; refuses empty files."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file (expected an MCAP recording)")
    topics = _topics(path)
    if DECISIONS_TOPIC in topics:
        return runtime_table(path)
    if any(t.startswith("/sim/") for t in topics):
        from fabric_jax.sim.recording import RecordingError, read_recording

        try:
            df = read_recording(path)
        except RecordingError as e:
            raise ValueError(str(e)) from None
        if len(df) == 0:
            raise ValueError(f"{path}: the simulator recording has no steps")
        return df
    raise ValueError(f"{path}: neither a runtime recording ({DECISIONS_TOPIC}) nor a simulator recording "
                     f"(/sim/pair<p>/... channels); topics: {', '.join(sorted(topics)) or 'none'}")
