"""The runtime: protocol + trigger logic + FABRIC agent + recording, synchronous or in real time.

``Runtime`` is the Python API and the synchronous engine: ``handle_line`` / ``handle`` answer a
line / message at once (timeouts are simulated from the timestamps, see ``advance``), which
makes replays and tests deterministic. ``RealtimeLoop`` runs the same engine with a worker
thread: lines are validated and triggered where they arrive, decisions run on the worker,
requests that arrive meanwhile wait in a ``DecisionQueue`` (latest wins, interrupts first), and
timeouts fire from the wall clock when no input arrives.

A refused line leaves every state unchanged and is answered with {"error": ...}; no line can
stop the runtime. A failure of the runtime itself (a bug, a recording that can no longer be
written) is answered once with {"error": ..., "fatal": true} and ends that stream
(``RuntimeFailure``); a state file that cannot be written at a task end is recovered: the
type belief stays in memory, the task_end event carries a "warning", the next task end retries.

Socket clients are served concurrently, each in its own session (``Runtime.new_session``): its
own clock, trigger and task, the export, settings, recorder and state file shared; a session
starts from the type belief of the latest task finished by any session.

The robot is taken to be moving after a decision for a motion (any action but idle/cancel)
until a decision for idle/cancel, unless the input reports "moving": from the first such
report on, the reports rule (a forced cancel still marks the robot as stopping).
"""

from __future__ import annotations

import json
import math
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

from fabric_jax.artifacts.export import ArtifactError, load_artifacts
from fabric_jax.runtime.core import FabricAgent
from fabric_jax.runtime.protocol import InputError, Message, parse_line, read_lines
from fabric_jax.runtime.recorder import McapRecorder, RecordingError, read_messages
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

__all__ = ["Runtime", "RealtimeLoop", "RuntimeFailure", "serve_socket", "run_stream", "replay", "iter_replay",
           "check_state_path"]

_STILL = ("idle", "cancel")


class RuntimeFailure(RuntimeError):
    """The runtime itself failed (not the input): no more decisions on this stream."""


def check_state_path(path) -> None:
    """``ArtifactError`` unless a state file can be written at ``path`` (made at start, not at the first task end).

    Creates missing parent directories and a temporary file next to it, which it removes.
    """
    path = Path(path)
    if path.is_dir():
        raise ArtifactError(str(path), "<file>", "is a directory, expected a state file path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".check", dir=path.parent)
        os.close(fd)
        os.unlink(tmp)
        if path.exists() and not os.access(path, os.W_OK):
            raise PermissionError(13, "the file is not writable")
    except OSError as e:
        raise ArtifactError(str(path), "<file>", f"cannot write the state file there ({e.strerror or e})") from None


def _precheck_state_file(path) -> None:
    """Refuse, naming the file, a state file that ``json`` cannot even read (huge integers, deep nesting)."""
    path = Path(path)
    if not path.is_file():
        return
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as e:
        raise ArtifactError(str(path), "<json>", f"unreadable state file ({str(e).split(';')[0]})") from None
    lb = d.get("log_belief") if isinstance(d, dict) else None
    for i, x in enumerate(lb if isinstance(lb, list) else ()):
        if isinstance(x, int) and not isinstance(x, bool):
            try:
                float(x)
            except OverflowError:
                raise ArtifactError(str(path), "log_belief", f"entry {i} is an integer of {len(str(x))} digits, "
                                    "expected a log-probability") from None


class Runtime:
    """One robot's runtime. Not thread-safe by itself (``RealtimeLoop`` serialises access)."""

    def __init__(self, agent: FabricAgent, *, timeout: float = 3.0, recorder: McapRecorder | None = None,
                 session: int | None = None):
        self.agent = agent
        self.n_obs = agent.n_obs
        self.cfg = TriggerConfig.from_observables(agent.art.coding.observables, timeout)
        self.trigger = TriggerState()
        self.recorder = recorder
        self.session = session  # the client number of a socket session, recorded with every record
        self.last_t: float | None = None
        self.moving_reported = False  # once the robot reports "moving", its reports rule
        self.agent_kw = {"method": agent.method, "lookahead": agent.lookaheads is not None,
                         "lookahead_budget_s": agent.lookaheads[0].budget_s if agent.lookaheads else 0.03}
        self.seed = 0
        self.home = self  # the runtime whose agent holds the type belief shared by sessions
        self.belief_lock = threading.Lock()

    @classmethod
    def open(cls, export_dir, *, state_file=None, lookahead=False, lookahead_budget_s=0.03, method="ei",
             timeout=3.0, record=None, seed=0) -> "Runtime":
        """Load an export and build a runtime; ``record``: an MCAP path for every decision.

        ``ArtifactError`` for an export or state file that cannot be read or a state path that
        cannot be written; ``RecordingError`` for a recording target that cannot be written.
        """
        art = load_artifacts(export_dir)
        if state_file is not None:
            check_state_path(state_file)
            _precheck_state_file(state_file)
        agent = FabricAgent(art, method=method, lookahead=lookahead, lookahead_budget_s=lookahead_budget_s,
                            state_file=state_file, seed=seed)
        rec = McapRecorder(record, {"export": str(export_dir), "created": art.manifest["created"]}) if record else None
        rt = cls(agent, timeout=timeout, recorder=rec)
        rt.agent_kw = {"method": method, "lookahead": lookahead, "lookahead_budget_s": lookahead_budget_s}
        rt.seed = seed
        return rt

    def new_session(self, session: int) -> "Runtime":
        """A runtime for one more client: the same export, settings, recorder and state file; its own
        clock, trigger and task; the type belief of the latest finished task (of any session)."""
        home = self.home
        with home.belief_lock:
            lb, done = home.agent.log_type_belief.copy(), home.agent.tasks_completed
        agent = FabricAgent(home.agent.art, state_file=None, seed=home.seed + session, **home.agent_kw)
        agent.state_file = home.agent.state_file
        agent.log_type_belief, agent.tasks_completed = lb, done
        rt = Runtime(agent, timeout=self.cfg.timeout, recorder=self.recorder, session=session)
        rt.agent_kw, rt.seed, rt.home = home.agent_kw, home.seed, home
        return rt

    def close(self):
        if self.recorder is not None:
            self.recorder.close()

    # ---------------------------------------------------------------- building blocks

    def _record(self, kind: str, rec: dict, t) -> None:
        if self.recorder is not None:
            if self.session is not None:
                rec = {**rec, "session": self.session}
            self.recorder.write(kind, rec, t)

    def parse(self, line) -> Message | None:
        """The message of a line (None if blank) or ``InputError``; changes nothing."""
        try:
            return parse_line(line, self.n_obs, self.last_t)
        except InputError:
            raise
        except Exception as e:  # noqa: BLE001 -- whatever a line does, it is refused, never fatal
            raise InputError(f"line refused ({type(e).__name__}: {str(e)[:200]})") from None

    def error(self, exc: Exception, line=None) -> dict:
        out = {"error": str(exc)}
        if self.recorder is not None:
            if isinstance(line, (bytes, bytearray)):
                text = bytes(line[:4000]).decode("utf-8", "replace")
            else:
                text = line if isinstance(line, str) else ("" if line is None else repr(line))
            self._record("errors", {**out, "t": self.last_t, "line": text[:1000]}, self.last_t)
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
            self._record("observations", rec, msg.t)

    def reset_trigger(self) -> None:
        """At a task boundary: the next observation decides, no timeout before it."""
        self.trigger = TriggerState(moving=self.trigger.moving)

    def _end_task(self) -> dict:
        """End the agent's task, share its type belief with the other sessions, save it (recovering a failed write)."""
        agent, home = self.agent, self.home
        state_file, agent.state_file = agent.state_file, None
        try:
            out = agent.end_task()
        finally:
            agent.state_file = state_file
        with home.belief_lock:
            if home is not self:
                home.agent.log_type_belief, home.agent.tasks_completed = agent.log_type_belief.copy(), agent.tasks_completed
            if state_file is not None:
                try:
                    agent.save_state()
                except OSError as e:
                    out["warning"] = (f"type belief not saved to {state_file} ({e.strerror or e}); "
                                      "kept in memory, retried at the next task end")
        return out

    def event(self, name: str, t: float, reset_trigger: bool = True) -> dict:
        """Run a task event on the agent (and, unless the caller did at arrival, reset the trigger)."""
        if reset_trigger:
            self.reset_trigger()
        if name == "task_start":
            if self.agent.in_task:
                self._end_task()
            out = self.agent.start_task()
        else:
            if not self.agent.in_task:
                return {"t": t, "event": "task_end", "warning": "no task was open; nothing to update"}
            out = self._end_task()
        out = {"t": t, **out}
        self._record("events", out, t)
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
            self._record("decisions", rec, d.t)
        return d.line()

    def execute(self, req: Request) -> dict:
        return self.finish(*self.decide(req))

    # ---------------------------------------------------------------- synchronous API

    def advance(self, t: float) -> list[dict]:
        """Before a message at sensor time t: the timeouts due by t, collapsed into one decision.

        It fires at the latest deadline due by t (deadline + k·timeout <= t), so a gap of any
        length (a pause, or a clock jump such as relative to epoch time) gives one overdue
        timeout decision, never a burst. With input more often than every 2 timeouts this is
        what real time does; after a longer silence real time fires one per timeout.
        """
        dl = self.deadline()
        if dl is None or dl > t:
            return []
        step = self.cfg.timeout
        k = max(0, math.floor((t - dl) / step))
        while k > 0 and dl + k * step > t:  # float rounding of the division
            k -= 1
        req = self.timer(dl + k * step)
        return [] if req is None else [self.execute(req)]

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


def _failure_line(exc: BaseException) -> dict:
    return {"error": f"runtime failure, no more decisions on this stream: {type(exc).__name__}: {exc}", "fatal": True}


class RealtimeLoop:
    """Real-time driver: ``submit(line)`` from any thread; outputs go to ``write(line: str)``.

    Sensor time between inputs is estimated as last t + wall time elapsed since it arrived (or
    since the loop started, for a runtime that already has a last t). If the loop itself fails,
    ``failed`` holds the exception, one fatal error line is written, ``on_failure(exc)`` is
    called, and later input is ignored.
    """

    def __init__(self, runtime: Runtime, write, on_failure=None):
        self.rt = runtime
        self.write_line = write
        self.on_failure = on_failure
        self.queue = DecisionQueue()
        self.cv = threading.Condition()
        self.out_lock = threading.Lock()
        self.stopping = False
        self.failed: BaseException | None = None
        self._mono_at_last = time.monotonic()
        self.worker = threading.Thread(target=self._work, name="fabric-decide", daemon=True)
        self.worker.start()

    def _emit(self, d: dict):
        with self.out_lock:
            self.write_line(_dump(d))

    def _fail(self, exc: BaseException):
        with self.cv:
            if self.failed is not None:
                return
            self.failed = exc
            self.cv.notify_all()
        try:
            self._emit(_failure_line(exc))
        except Exception:  # noqa: BLE001 -- the output itself may be what failed
            pass
        if self.on_failure is not None:
            self.on_failure(exc)

    def _now(self) -> float | None:
        if self.rt.last_t is None:
            return None
        return self.rt.last_t + (time.monotonic() - self._mono_at_last)

    def submit(self, line) -> None:
        """Validate and trigger one line (its error answered at once); ignored once the loop failed."""
        if self.failed is not None:
            return
        try:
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
        except Exception as e:  # noqa: BLE001 -- e.g. the recording can no longer be written
            self._fail(e)

    def _next(self) -> Request | None:
        """The next request (waiting for it), or None to stop. Called with the lock held."""
        while True:
            if self.failed is not None or (self.stopping and not len(self.queue)):
                return None
            req = self.queue.pop()
            if req is not None:
                return req
            now, dl = self._now(), self.rt.deadline()
            if now is not None and dl is not None and now >= dl:
                req = self.rt.timer(now)
                if req is not None:
                    return req
            wait = None if (now is None or dl is None) else max(dl - now, 0.0) + 1e-4
            self.cv.wait(timeout=wait if not self.stopping else 0.05)

    def _work(self):
        try:
            while True:
                with self.cv:
                    req = self._next()
                    if req is None:
                        return
                    is_event = req.reason in ("task_start", "task_end")
                    out = self.rt.event(req.reason, req.t, reset_trigger=False) if is_event else None
                # decisions run outside the lock so input keeps being validated and queued meanwhile
                if out is None:
                    d, queue_ms = self.rt.decide(req)
                    with self.cv:
                        out = self.rt.finish(d, queue_ms)
                self._emit(out)
        except BaseException as e:  # noqa: BLE001 -- surfaced as a fatal error line, never a silent thread death
            self._fail(e)

    def close(self, timeout: float = 5.0):
        """Finish the queued work and stop the worker; ``RuntimeFailure`` if the loop had failed."""
        with self.cv:
            self.stopping = True
            self.cv.notify()
        self.worker.join(timeout)
        if self.failed is not None:
            raise RuntimeFailure(f"{type(self.failed).__name__}: {self.failed}") from self.failed


def run_stream(runtime: Runtime, lines, write=None, realtime: bool = True) -> None:
    """Answer every line of an iterable (e.g. ``read_lines`` over stdin) with ``write`` (default: stdout).

    ``RuntimeFailure`` (after one fatal error line) if the runtime fails; in real time the
    lines are read on a separate thread, so a failure ends the stream even while input waits.
    """
    if write is None:
        def write(s):
            sys.stdout.write(s + "\n")
            sys.stdout.flush()
    if not realtime:
        for line in lines:
            try:
                outs = runtime.handle_line(line)
            except Exception as e:  # noqa: BLE001
                try:
                    write(_dump(_failure_line(e)))
                except Exception:  # noqa: BLE001
                    pass
                raise RuntimeFailure(f"{type(e).__name__}: {e}") from e
            for out in outs:
                write(_dump(out))
        return
    stop = threading.Event()
    loop = RealtimeLoop(runtime, write, on_failure=lambda exc: stop.set())

    def feed():
        try:
            for line in lines:
                if loop.failed is not None:
                    break
                loop.submit(line)
        except Exception as e:  # noqa: BLE001 -- the input stream itself failed
            loop._fail(e)
        finally:
            stop.set()

    threading.Thread(target=feed, name="fabric-read", daemon=True).start()
    stop.wait()
    loop.close()


def serve_socket(runtime: Runtime, port: int = 0, *, host: str = "127.0.0.1", max_connections: int | None = None,
                 ready=None, realtime: bool = True, max_clients: int = 64, idle_timeout: float | None = None,
                 log=None) -> None:
    """Serve JSON lines on a localhost TCP socket, clients concurrently, each in its own session.

    ``port=0`` picks a free port; ``ready(port)`` is called once listening. Only loopback
    addresses are accepted for ``host``. Client k (1, 2, ...) gets ``runtime.new_session(k)`` and
    the answers to its own lines. At most ``max_clients`` at once (more are told so and closed);
    a client silent for ``idle_timeout`` seconds is closed (None: never; silence never blocks
    others). A runtime failure ends that client's session with a fatal error line. Returns
    after ``max_connections`` clients have connected and finished (None: never).
    ``log(message)`` hears of connections and failures.
    """
    if not (host.startswith("127.") or host in ("localhost", "::1")):
        raise ValueError(f"refusing to listen on {host!r}: the runtime serves localhost only")
    if not (isinstance(port, int) and 0 <= port <= 65535):
        raise ValueError(f"port {port!r} is not a TCP port (0-65535; 0 picks a free one)")
    log = log or (lambda msg: None)
    slots = threading.BoundedSemaphore(max_clients)
    threads = []
    with socket.create_server((host, port)) as srv:
        if ready is not None:
            ready(srv.getsockname()[1])
        served = 0
        while max_connections is None or served < max_connections:
            conn, _ = srv.accept()
            served += 1
            if not slots.acquire(blocking=False):
                with conn:
                    try:
                        conn.sendall((_dump({"error": f"too many clients (at most {max_clients} at once); "
                                                      "connection closed"}) + "\n").encode())
                    except OSError:
                        pass
                log(f"client {served} refused: {max_clients} clients connected")
                continue
            th = threading.Thread(target=_serve_client, args=(runtime, conn, served, realtime, idle_timeout, log, slots),
                                  name=f"fabric-client-{served}", daemon=True)
            th.start()
            threads = [t for t in threads if t.is_alive()] + [th]
        for th in threads:
            th.join()


def _serve_client(runtime, conn, k, realtime, idle_timeout, log, slots):
    """One client's session: read bounded lines, answer them; close on EOF, silence, or failure."""
    try:
        with conn:
            conn.settimeout(idle_timeout)
            sess = runtime.new_session(k)
            send_lock = threading.Lock()
            gone = threading.Event()

            def write(s):
                if gone.is_set():
                    return
                try:
                    with send_lock:
                        conn.sendall((s + "\n").encode())
                except OSError:
                    gone.set()  # the client went away (or stopped reading past the timeout)

            def read():
                try:
                    return conn.recv(65536)
                except TimeoutError:
                    write(_dump({"error": f"no input for {idle_timeout:g} s; connection closed"}))
                    return b""
                except OSError:
                    return b""

            log(f"client {k} connected")
            try:
                run_stream(sess, read_lines(read), write, realtime=realtime)
            except RuntimeFailure as e:
                log(f"client {k}: {e}")
            log(f"client {k} disconnected")
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
    finally:
        slots.release()


def iter_replay(runtime: Runtime, in_path, topic: str = "/fabric/observations"):
    """Feed a recording's observation channel through ``runtime`` (synchronously, simulated timeouts),
    yielding the output lines as they come.

    Records of socket sessions (``"session": k``) are replayed through one session each
    (``runtime.new_session(k)``), in log-time order. ``RecordingError`` naming the file if it
    cannot be read. The decisions go to the runtime's recorder (give it the output MCAP).
    """
    sessions: dict = {}
    for line in read_messages(Path(in_path), topic):
        rt = runtime
        try:
            d = json.loads(line)
        except (ValueError, RecursionError):
            d = None
        k = d.get("session") if isinstance(d, dict) else None
        if isinstance(k, int) and not isinstance(k, bool):  # anything else stays in the line and is refused
            del d["session"]
            if k not in sessions:
                sessions[k] = runtime.new_session(k)
            rt, line = sessions[k], json.dumps(d)
        yield from rt.handle_line(line)


def replay(runtime: Runtime, in_path, topic: str = "/fabric/observations") -> list[dict]:
    """``iter_replay`` as a list."""
    return list(iter_replay(runtime, in_path, topic))
