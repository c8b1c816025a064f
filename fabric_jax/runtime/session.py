"""The runtime: protocol + trigger logic + FABRIC agent + recording, synchronous or in real time.

``Runtime`` is the Python API and the synchronous engine: ``handle_line`` / ``handle`` answer a
line / message at once (timeouts are simulated from the timestamps: before a message at t every
timeout due by t fires first), which makes replays and tests deterministic. ``RealtimeLoop``
runs the same engine with a worker thread: lines are validated and triggered where they arrive,
decisions run on the worker, requests that arrive meanwhile wait in a ``DecisionQueue`` (latest
wins, interrupts first), and timeouts fire from the wall clock when no input arrives.

A refused line leaves every state unchanged and is answered with {"error": ...}.

The robot is taken to be moving after a decision for a motion (any action but idle/cancel)
until a decision for idle/cancel, unless the input reports "moving": from the first such
report on, the reports rule (a forced cancel still marks the robot as stopping).
"""

from __future__ import annotations

import json
import socket
import sys
import threading
import time
from pathlib import Path

from fabric_jax.artifacts.export import load_artifacts
from fabric_jax.runtime.core import FabricAgent
from fabric_jax.runtime.protocol import InputError, Message, parse_line
from fabric_jax.runtime.recorder import McapRecorder, read_messages
from fabric_jax.runtime.trigger import (
    DecisionQueue,
    Request,
    TriggerConfig,
    TriggerState,
    next_deadline,
    on_observation,
    on_timer,
    set_moving,
)

__all__ = ["Runtime", "RealtimeLoop", "serve_socket", "replay"]

_STILL = ("idle", "cancel")


class Runtime:
    """One robot's runtime. Not thread-safe by itself (``RealtimeLoop`` serialises access)."""

    def __init__(self, agent: FabricAgent, *, timeout: float = 3.0, recorder: McapRecorder | None = None):
        self.agent = agent
        self.n_obs = agent.n_obs
        self.cfg = TriggerConfig.from_observables(agent.art.coding.observables, timeout)
        self.trigger = TriggerState()
        self.recorder = recorder
        self.last_t: float | None = None
        self.moving_reported = False  # once the robot reports "moving", its reports rule

    @classmethod
    def open(cls, export_dir, *, state_file=None, lookahead=False, lookahead_budget_s=0.03, method="ei",
             timeout=3.0, record=None, seed=0) -> "Runtime":
        """Load an export and build a runtime; ``record``: an MCAP path for every decision."""
        art = load_artifacts(export_dir)
        agent = FabricAgent(art, method=method, lookahead=lookahead, lookahead_budget_s=lookahead_budget_s,
                            state_file=state_file, seed=seed)
        rec = McapRecorder(record, {"export": str(export_dir), "created": art.manifest["created"]}) if record else None
        return cls(agent, timeout=timeout, recorder=rec)

    def close(self):
        if self.recorder is not None:
            self.recorder.close()

    # ---------------------------------------------------------------- building blocks

    def parse(self, line) -> Message | None:
        """The message of a line (None if blank) or ``InputError``; changes nothing."""
        return parse_line(line, self.n_obs, self.last_t)

    def error(self, exc: Exception, line=None) -> dict:
        out = {"error": str(exc)}
        if self.recorder is not None:
            text = line.decode("utf-8", "replace") if isinstance(line, bytes) else (line or "")
            self.recorder.write("errors", {**out, "t": self.last_t, "line": text[:1000]}, self.last_t)
        return out

    def accept(self, msg: Message) -> None:
        """Commit a valid message's time and moving flag, and record it."""
        self.last_t = msg.t
        if msg.moving is not None:
            self.moving_reported = True
            self.trigger = set_moving(self.trigger, msg.moving)
        if self.recorder is not None:
            rec = {"t": msg.t}
            if msg.obs is not None:
                rec["obs"] = list(msg.obs)
            if msg.event is not None:
                rec["event"] = msg.event
            if msg.moving is not None:
                rec["moving"] = msg.moving
            self.recorder.write("observations", rec, msg.t)

    def reset_trigger(self) -> None:
        """At a task boundary: the next observation decides, no timeout before it."""
        self.trigger = TriggerState(moving=self.trigger.moving)

    def event(self, name: str, t: float, reset_trigger: bool = True) -> dict:
        """Run a task event on the agent (and, unless the caller did at arrival, reset the trigger)."""
        if reset_trigger:
            self.reset_trigger()
        if name == "task_start":
            out = self.agent.start_task()
        else:
            if not self.agent.in_task:
                return {"t": t, "event": "task_end", "warning": "no task was open; nothing to update"}
            out = self.agent.end_task()
        out = {"t": t, **out}
        if self.recorder is not None:
            self.recorder.write("events", out, t)
        return out

    def trigger_for(self, msg: Message) -> Request | None:
        self.trigger, decide, reason = on_observation(self.trigger, self.cfg, msg.obs, msg.t)
        return Request(msg.obs, msg.t, reason, time.perf_counter()) if decide else None

    def timer(self, t: float) -> Request | None:
        self.trigger, decide, reason = on_timer(self.trigger, self.cfg, t)
        return Request(self.trigger.last_obs, t, reason, time.perf_counter()) if decide else None

    def deadline(self) -> float | None:
        return next_deadline(self.trigger, self.cfg)

    def decide(self, req: Request):
        """The agent's decision for a request (touches only the agent)."""
        start = time.perf_counter()
        d = self.agent.decide(req.obs, req.t, req.reason, force_cancel=req.reason == "warning_cancel")
        return d, max(0.0, (start - req.queued_at) * 1e3) if req.queued_at else 0.0

    def finish(self, d, queue_ms: float = 0.0) -> dict:
        """Update the moving flag from a decision (unless the robot reports it), record it; the output line."""
        if not self.moving_reported or d.method == "cancel":
            self.trigger = set_moving(self.trigger, d.action not in _STILL)
        if self.recorder is not None:
            rec = d.record(self.agent.type_belief.tolist())
            rec["queue_ms"] = queue_ms
            self.recorder.write("decisions", rec, d.t)
        return d.line()

    def execute(self, req: Request) -> dict:
        return self.finish(*self.decide(req))

    # ---------------------------------------------------------------- synchronous API

    def advance(self, t: float) -> list[dict]:
        """Fire every timeout due by sensor time t (in order); their decisions."""
        outs = []
        while (dl := self.deadline()) is not None and dl <= t:
            req = self.timer(dl)
            if req is None:
                break
            outs.append(self.execute(req))
        return outs

    def handle(self, msg: Message) -> list[dict]:
        outs = self.advance(msg.t)
        self.accept(msg)
        if msg.event == "task_start":
            outs.append(self.event("task_start", msg.t))
        if msg.obs is not None:
            req = self.trigger_for(msg)
            if req is not None:
                outs.append(self.execute(req))
        if msg.event == "task_end":
            outs.append(self.event("task_end", msg.t))
        return outs

    def handle_line(self, line) -> list[dict]:
        """Answer one input line: decisions/events, or [{"error": ...}] with the state unchanged."""
        try:
            msg = self.parse(line)
        except InputError as e:
            return [self.error(e, line)]
        if msg is None:
            return []
        return self.handle(msg)

    def observe(self, t: float, obs, *, event=None, moving=None) -> list[dict]:
        """Python API: one observation (n booleans) at time t; raises ``InputError`` on bad input."""
        msg = parse_line(json.dumps({k: v for k, v in {"t": t, "obs": None if obs is None else [bool(x) for x in obs],
                                                       "event": event, "moving": moving}.items() if v is not None}),
                         self.n_obs, self.last_t)
        return self.handle(msg)

    def task_start(self, t: float) -> list[dict]:
        return self.observe(t, None, event="task_start")

    def task_end(self, t: float) -> list[dict]:
        return self.observe(t, None, event="task_end")


def _dump(d: dict) -> str:
    return json.dumps(d, allow_nan=False, separators=(",", ":"))


class RealtimeLoop:
    """Real-time driver: ``submit(line)`` from any thread; outputs go to ``write(line: str)``.

    Sensor time between inputs is estimated as last t + wall time elapsed since it arrived.
    """

    def __init__(self, runtime: Runtime, write):
        self.rt = runtime
        self.write_line = write
        self.queue = DecisionQueue()
        self.cv = threading.Condition()
        self.out_lock = threading.Lock()
        self.stopping = False
        self._mono_at_last = None
        self.worker = threading.Thread(target=self._work, name="fabric-decide", daemon=True)
        self.worker.start()

    def _emit(self, d: dict):
        with self.out_lock:
            self.write_line(_dump(d))

    def _now(self) -> float | None:
        if self.rt.last_t is None:
            return None
        return self.rt.last_t + (time.monotonic() - self._mono_at_last)

    def submit(self, line) -> None:
        with self.cv:
            try:
                msg = self.rt.parse(line)
            except InputError as e:
                self._emit(self.rt.error(e, line))
                return
            if msg is None:
                return
            self.rt.accept(msg)
            self._mono_at_last = time.monotonic()
            if msg.event == "task_start":
                self.rt.reset_trigger()
                self.queue.push(Request((), msg.t, "task_start", time.perf_counter()))
            if msg.obs is not None:
                req = self.rt.trigger_for(msg)
                if req is not None:
                    self.queue.push(req)
                else:
                    self.queue.refresh(msg.obs, msg.t)
            if msg.event == "task_end":
                self.rt.reset_trigger()
                self.queue.push(Request((), msg.t, "task_end", time.perf_counter()))
            self.cv.notify()

    def _work(self):
        while True:
            with self.cv:
                while True:
                    if self.stopping and not len(self.queue):
                        return
                    req = self.queue.pop()
                    if req is not None:
                        break
                    now, dl = self._now(), self.rt.deadline()
                    if now is not None and dl is not None and now >= dl:
                        req = self.rt.timer(now)
                        if req is not None:
                            break
                    wait = None if (now is None or dl is None) else max(dl - now, 0.0) + 1e-4
                    self.cv.wait(timeout=wait if not self.stopping else 0.05)
                if req.reason in ("task_start", "task_end"):
                    out = self.rt.event(req.reason, req.t, reset_trigger=False)
                else:
                    out = None
            # decisions run outside the lock so input keeps being validated and queued meanwhile
            if out is None:
                d, queue_ms = self.rt.decide(req)
                with self.cv:
                    out = self.rt.finish(d, queue_ms)
            self._emit(out)

    def close(self, timeout: float = 5.0):
        """Finish the queued work and stop the worker."""
        with self.cv:
            self.stopping = True
            self.cv.notify()
        self.worker.join(timeout)


def serve_socket(runtime: Runtime, port: int = 0, *, host: str = "127.0.0.1", max_connections: int | None = None,
                 ready=None, realtime: bool = True) -> None:
    """Serve JSON lines on a localhost TCP socket, one client at a time; answers go to the client.

    ``port=0`` picks a free port; ``ready(port)`` is called once listening. Only loopback
    addresses are accepted for ``host``. Returns after ``max_connections`` clients (None: never).
    """
    if not (host.startswith("127.") or host in ("localhost", "::1")):
        raise ValueError(f"refusing to listen on {host!r}: the runtime serves localhost only")
    with socket.create_server((host, port)) as srv:
        if ready is not None:
            ready(srv.getsockname()[1])
        served = 0
        while max_connections is None or served < max_connections:
            conn, _ = srv.accept()
            served += 1
            with conn, conn.makefile("rwb", buffering=0) as f:
                def write(s, f=f):
                    try:
                        f.write((s + "\n").encode())
                    except OSError:
                        pass
                if realtime:
                    loop = RealtimeLoop(runtime, write)
                    for line in f:
                        loop.submit(line)
                    loop.close()
                else:
                    for line in f:
                        for out in runtime.handle_line(line):
                            write(_dump(out))


def run_stream(runtime: Runtime, lines, write=None, realtime: bool = True) -> None:
    """Answer every line of an iterable (e.g. stdin) with ``write`` (default: stdout)."""
    if write is None:
        def write(s):
            sys.stdout.write(s + "\n")
            sys.stdout.flush()
    if realtime:
        loop = RealtimeLoop(runtime, write)
        for line in lines:
            loop.submit(line)
        loop.close()
    else:
        for line in lines:
            for out in runtime.handle_line(line):
                write(_dump(out))


def replay(runtime: Runtime, in_path, topic: str = "/fabric/observations") -> list[dict]:
    """Feed a recording's observation channel through ``runtime`` (synchronously, simulated timeouts).

    The decisions go to the runtime's recorder (give it the output MCAP); returns the output lines.
    """
    outs = []
    for line in read_messages(Path(in_path), topic):
        outs.extend(runtime.handle_line(line))
    return outs
