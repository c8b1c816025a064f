"""MCAP recording of everything the runtime sees and decides, and reading recordings back.

Channels (JSON messages, JSON-schema described; log_time = the message's ``t`` in ns):

- ``/fabric/observations``: the accepted input messages ({"t", "obs"?, "event"?, "moving"?}),
  the channel ``replay`` reads;
- ``/fabric/decisions``: one per decision: t, reason, obs, obs_class, abps_code, belief,
  action, action_index, policy, policy_index, task, step, method, value, recovered,
  latency_ms, queue_ms, depth, type_belief;
- ``/fabric/events``: task_start (policy chosen) / task_end (type belief after the update);
- ``/fabric/errors``: refused input lines and the reason.

With several socket clients every record of client k carries ``"session": k`` (1, 2, ...).

The decisions and task ends are also written on the shared view topics of ``fabric_jax.foxglove``
(state belief with state names, action/policy timeline, type belief; the conveyor scene once at
the start), the topics and schemas the simulator's recordings use, and the Foxglove layout is
written beside the file (``<file>.layout.json``): a lab session and its simulated twin open in
the same layout. Log times are the recorder's wall-clock start plus the messages' ``t`` (s).
Problems with a recording are ``RecordingError``s naming the file: a target that cannot be
written fails when the recorder is made (the header is written and flushed at once), a file
that is missing, empty, not MCAP or truncated fails when read.
"""

from __future__ import annotations

import json
import queue
import threading
from pathlib import Path

__all__ = ["McapRecorder", "RecordingError", "read_messages", "TOPICS"]

TOPICS = {
    "observations": "/fabric/observations",
    "decisions": "/fabric/decisions",
    "events": "/fabric/events",
    "errors": "/fabric/errors",
}

_NUM_LIST = {"type": "array", "items": {"type": "number"}}
_SCHEMAS = {
    "observations": {
        "title": "fabric.Observation", "type": "object",
        "properties": {"t": {"type": "number"}, "obs": {"type": "array", "items": {"type": "boolean"}},
                       "event": {"type": "string"}, "moving": {"type": "boolean"}},
        "required": ["t"],
    },
    "decisions": {
        "title": "fabric.Decision", "type": "object",
        "properties": {
            "t": {"type": "number"}, "reason": {"type": "string"}, "action": {"type": "string"},
            "action_index": {"type": "integer"}, "obs": {"type": "array", "items": {"type": "boolean"}},
            "obs_class": {"type": "integer"}, "abps_code": {"type": "integer"}, "belief": _NUM_LIST,
            "type_belief": _NUM_LIST, "policy": {"type": "string"}, "policy_index": {"type": "integer"},
            "task": {"type": "integer"}, "step": {"type": "integer"}, "method": {"type": "string"},
            "value": {"type": ["number", "null"]}, "recovered": {"type": "boolean"},
            "latency_ms": {"type": "number"}, "queue_ms": {"type": "number"}, "depth": {"type": "integer"},
        },
        "required": ["t", "reason", "action", "belief", "latency_ms"],
    },
    "events": {"title": "fabric.Event", "type": "object",
               "properties": {"t": {"type": "number"}, "event": {"type": "string"}}, "required": ["event"]},
    "errors": {"title": "fabric.Error", "type": "object",
               "properties": {"t": {"type": ["number", "null"]}, "error": {"type": "string"},
                              "line": {"type": "string"}}, "required": ["error"]},
}


class RecordingError(Exception):
    """An MCAP recording that cannot be written or read; the message names the file."""


def _export_type_names(metadata) -> list | None:
    """The type names of the export named by ``metadata["export"]`` (its abps.json), if readable."""
    d = (metadata or {}).get("export")
    if not d:
        return None
    try:
        names = json.loads((Path(d) / "abps.json").read_text()).get("type_names")
    except (OSError, ValueError, AttributeError):
        return None
    return [str(x) for x in names] if isinstance(names, list) else None


_MAX_NS = 2**64 - 1  # MCAP log times are unsigned 64-bit nanoseconds
# Bytes of messages per compressed chunk: a busy session's records reach the file within about a
# second (less is lost if the process is killed) and the compression buffers stay small.
CHUNK_BYTES = 64 * 1024
_QUEUE = 10_000  # records waiting for the writer thread; a full queue makes write() wait (nothing dropped)
_STOP = object()


class McapRecorder:
    """Append JSON records to an MCAP file; thread-safe; ``close()`` (or ``with``) finishes it.

    ``write`` serialises the record and queues it; one writer thread appends, compresses and
    writes chunks, so the callers (decision threads) never wait on compression or the disk, and
    the MCAP buffers live in one thread's heap (with writes from 20 threads, the glibc per-thread
    heaps otherwise grew the process by ~30 MB). ``RecordingError`` naming the file: at once if
    the file cannot be created or written (the header is flushed here); from the next ``write``
    or from ``close`` if a write failed later (e.g. the disk filled up).
    """

    def __init__(self, path: str | Path, metadata: dict | None = None, start_time: float | None = None,
                 state_names=None, type_names=None):
        from mcap.writer import Writer

        from fabric_jax import foxglove as fx

        self._start = fx.now() if start_time is None else float(start_time)
        self._state_names = None if state_names is None else [str(x) for x in state_names]
        self._type_names = [str(x) for x in type_names] if type_names is not None else _export_type_names(metadata)
        self.path = Path(path)
        self._f = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "wb")
            self._w = Writer(self._f, chunk_size=CHUNK_BYTES)
            self._w.start(profile="", library="fabric_jax.runtime")
            self._w.add_metadata("fabric", {**{str(k): str(v) for k, v in (metadata or {}).items()},
                                            "start_time": repr(self._start)})
            self._ch = {}
            for key, topic in TOPICS.items():
                sid = self._w.register_schema(name=_SCHEMAS[key]["title"], encoding="jsonschema",
                                              data=json.dumps(_SCHEMAS[key]).encode())
                self._ch[key] = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            for key, topic in fx.VIEW_TOPICS.items():
                sid = self._w.register_schema(name=fx.SCHEMA_NAMES[key], encoding="jsonschema",
                                              data=json.dumps(fx.VIEW_SCHEMAS[key]).encode())
                self._ch["view/" + key] = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            ns0 = fx.log_time_ns(self._start, 0.0)
            self._w.add_message(self._ch["view/scene"], log_time=ns0, publish_time=ns0, sequence=0,
                                data=json.dumps(fx.scene_message(0.0, self._start)).encode())
            self._f.flush()  # a full or unwritable target fails here, not at the end
            fx.write_layout(self.path)
        except OSError as e:
            if self._f is not None:
                try:
                    self._f.close()
                except OSError:
                    pass
            raise RecordingError(f"cannot record to {self.path}: {e.strerror or e}") from None
        self._lock = threading.Lock()
        self._closed = False
        self._error: str | None = None
        self._q: queue.Queue = queue.Queue(_QUEUE)
        self._thread = threading.Thread(target=self._run, name="fabric-record", daemon=True)
        self._thread.start()

    def _run(self):
        seq = 0
        while True:
            item = self._q.get()
            if item is _STOP:
                break
            if self._error is not None:
                continue  # the file is broken: drain, the callers are told
            kind, ns, data = item
            seq += 1
            try:
                self._w.add_message(self._ch[kind], log_time=ns, data=data, publish_time=ns, sequence=seq)
            except OSError as e:
                self._error = f"cannot write the recording {self.path}: {e.strerror or e}"
        try:
            if self._error is None:
                self._w.finish()
        except OSError as e:
            self._error = f"cannot finish the recording {self.path}: {e.strerror or e}"
        finally:
            try:
                self._f.close()
            except OSError as e:
                self._error = self._error or f"cannot finish the recording {self.path}: {e.strerror or e}"

    def write(self, kind: str, record: dict, t: float | None = None) -> None:
        if self._error is not None:
            raise RecordingError(self._error)
        from fabric_jax import foxglove as fx

        ns = fx.log_time_ns(self._start, t)
        items = [(kind, ns, json.dumps(record, allow_nan=False).encode())]
        for vkind, msg in self._view(kind, record, t):
            items.append(("view/" + vkind, ns, json.dumps(msg, allow_nan=False).encode()))
        with self._lock:
            if self._closed:
                return
            for item in items:
                self._q.put(item)  # under the lock: arrival order, and nothing queued after the stop

    def _view(self, kind: str, record: dict, t):
        """The shared view messages (``fabric_jax.foxglove``) of a decision or a task end."""
        from fabric_jax import foxglove as fx
        from fabric_jax import vocab

        tt = 0.0 if t is None else float(t)
        pair = int(record.get("session", 0) or 0)
        if kind == "decisions" and isinstance(record.get("belief"), list):
            b = record["belief"]
            names = self._state_names or (vocab.APOMDP_STATES if len(b) == len(vocab.APOMDP_STATES) else None)
            yield "state_belief", fx.state_belief_message(tt, b, names, None, pair, record.get("task"),
                                                          record.get("step"))
            if "action" in record:
                yield "timeline", fx.timeline_message(tt, record["action"], int(record.get("action_index", -1)),
                                                      record.get("policy"), record.get("policy_index"), pair,
                                                      record.get("task"), record.get("step"))
        elif kind == "events" and record.get("event") == "task_end" and isinstance(record.get("type_belief"), list):
            yield "type_belief", fx.type_belief_message(tt, record["type_belief"], self._type_names, None, pair,
                                                        record.get("task"))

    def close(self) -> None:
        """Write what is queued, finish the file; ``RecordingError`` if any write failed."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._q.put(_STOP)
        self._thread.join()
        if self._error is not None:
            raise RecordingError(self._error)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_messages(path: str | Path, topic: str = TOPICS["observations"]):
    """Yield the messages of ``topic`` as text lines in log-time order.

    ``RecordingError`` naming the file if it is missing, empty, not MCAP, truncated or corrupt,
    or has no ``topic`` channel. Read lazily: an error inside the file may come after messages.
    """
    from mcap.reader import make_reader

    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise RecordingError(f"cannot read the recording {path}: {e.strerror or e}") from None
    with f:
        try:
            if path.stat().st_size == 0:
                raise RecordingError(f"{path}: empty file, not an MCAP recording")
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is not None and not any(ch.topic == topic for ch in summary.channels.values()):
                raise RecordingError(f"{path}: no {topic} channel in this MCAP file (channels: "
                                     f"{', '.join(sorted(ch.topic for ch in summary.channels.values())) or 'none'})")
            for _schema, _channel, message in reader.iter_messages(topics=[topic], log_time_order=True):
                yield message.data.decode("utf-8", errors="replace")
        except RecordingError:
            raise
        except Exception as e:  # noqa: BLE001 -- mcap raises its own, struct and decompression errors
            what = type(e).__name__ + (f": {e}" if str(e) else "")
            raise RecordingError(f"{path}: not a readable MCAP recording (truncated or corrupt? {what})") from None
