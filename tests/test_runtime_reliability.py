"""Runtime reliability (issue 15, items 1-6): every socket client is served, no line can kill
the process, runtime failures surface, timestamp jumps give one decision, silence and huge
lines block nobody, bad recordings and targets fail at start with a clear message.

Socket tests use 127.0.0.1 with ephemeral ports, a bounded number of clients and timeouts.
"""

import io
import json
import queue
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from fabric_jax.runtime import RealtimeLoop, Runtime, replay, serve_socket
from fabric_jax.runtime.protocol import MAX_LINE, LineTooLong, read_lines
from fabric_jax.runtime.recorder import TOPICS, McapRecorder, RecordingError, read_messages
from fabric_jax.runtime.session import RuntimeFailure, iter_replay, run_stream
from fabric_jax.runtime.synthetic import OBSERVABLES, write_random_export
from tests.memory import traced_peak

N = len(OBSERVABLES)
DETECTED = [True] + [False] * (N - 1)
LOOKING = [True, True] + [False] * (N - 2)
GRASP = [True, False, True] + [False] * (N - 3)
CLI = [sys.executable, "-m", "fabric_jax.runtime"]


def line(t, obs=None, **kw):
    d = {"t": t, **kw}
    if obs is not None:
        d["obs"] = obs
    return json.dumps(d)


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    return write_random_export(tmp_path_factory.mktemp("rtrel") / "export", seed=7)


def kinds(outs):
    return [next(k for k in ("event", "reason", "error") if k in o) and (o.get("event") or o.get("reason") or "error")
            for o in outs]


# --------------------------------------------------------------------------- socket helpers


def start_server(rt, **kw):
    ports = queue.Queue()
    th = threading.Thread(target=serve_socket, args=(rt, 0), kwargs={"ready": ports.put, **kw}, daemon=True)
    th.start()
    return th, ports.get(timeout=10)


class Client:
    """A line client on 127.0.0.1 with a 10 s timeout on every read."""

    def __init__(self, port):
        self.s = socket.create_connection(("127.0.0.1", port), timeout=10)
        self.f = self.s.makefile("rb")

    def send(self, *lines):
        self.s.sendall("".join(x + "\n" for x in lines).encode())

    def read(self):
        raw = self.f.readline()
        assert raw, "connection closed before an answer"
        return json.loads(raw)

    def read_until(self, pred, limit=50):
        for _ in range(limit):
            o = self.read()
            if pred(o):
                return o
        raise AssertionError("no matching answer")

    def close(self):
        self.f.close()
        self.s.close()


def first_decision(c, t0=0.0):
    c.send(line(t0, DETECTED))
    return c.read_until(lambda o: "action" in o)


# --------------------------------------------------------------------------- 1. every client gets decisions


def test_realtime_loop_on_a_runtime_that_already_has_a_clock_decides_and_times_out(export):
    # issue 15.1: a RealtimeLoop made for a runtime whose last_t is set (a reconnect) had no wall
    # clock reference and its decision thread died in _now()
    rt = Runtime.open(export, timeout=0.05)
    rt.handle_line(line(5.0, DETECTED))
    got = queue.Queue()
    loop = RealtimeLoop(rt, lambda s: got.put(json.loads(s)))
    loop.submit(line(5.01, LOOKING))
    outs = [got.get(timeout=10) for _ in range(2)]
    assert [o["reason"] for o in outs] == ["action_change", "timeout"]
    loop.close()
    assert loop.failed is None and not loop.worker.is_alive()


def test_sequential_socket_clients_all_get_decisions(export):
    rt = Runtime.open(export)
    th, port = start_server(rt, max_connections=3)
    for k in range(3):
        c = Client(port)
        c.send(line(0.0, event="task_start"))
        assert c.read()["event"] == "task_start"
        d = first_decision(c, 0.1)
        assert d["reason"] == "first_observation" and d["action"] in rt.agent.art.models[0].actions
        c.send(line(0.2, LOOKING, event="task_end"))
        assert c.read_until(lambda o: "event" in o)["event"] == "task_end"
        c.close()
    th.join(10)
    assert not th.is_alive()
    assert rt.agent.tasks_completed == 3  # each session's finished task reaches the shared type belief


def test_concurrent_socket_clients_all_get_decisions_and_their_own_answers(export):
    rt = Runtime.open(export)
    th, port = start_server(rt, max_connections=5)
    clients = [Client(port) for _ in range(5)]
    for k, c in enumerate(clients):  # each has its own clock: 10 + k would be "backwards" for a shared one
        c.send(line(10.0 - k, DETECTED), "not json")
    for k, c in enumerate(clients):
        answers = [c.read(), c.read()]
        assert sorted(kinds(answers)) == ["error", "first_observation"]
        assert next(o for o in answers if "action" in o)["t"] == 10.0 - k
        c.send(line(11.0, LOOKING))
        assert c.read()["reason"] == "action_change"
    for c in clients:
        c.close()
    th.join(10)
    assert not th.is_alive()


# --------------------------------------------------------------------------- 2. no line kills the process

NASTY = [
    line(int("9" * 400), DETECTED),  # float() overflows
    '{"t": 1, "obs": [' + "1" * 5000 + "]}",  # over 4300 digits: json refuses to convert
    '{"t": ' + "1" * 5000 + "}",
    '{"' + "x" * 100 + '": ' + "7" * 4000 + ', "t": 1}',
    "[" * 100_000,
    '{"t": 1, "obs": ' + "[" * 900 + "]" * 900 + "}",
    '{"t": 1e999, "obs": []}',
    json.dumps({"t": 1.0, "obs": [10**300] * N}),
    json.dumps({f"k{i}": i for i in range(2000)}),
    "\x00\x01\x02",
    "\ud800",
]


@pytest.mark.parametrize("bad", NASTY, ids=range(len(NASTY)))
def test_nasty_line_is_refused_with_a_message_sync_and_realtime(export, bad):
    rt = Runtime.open(export)
    rt.handle_line(line(0.5, DETECTED))
    out = rt.handle_line(bad)
    assert len(out) == 1 and isinstance(out[0].get("error"), str) and len(out[0]["error"]) < 500
    assert rt.last_t == 0.5
    got = queue.Queue()
    loop = RealtimeLoop(rt, lambda s: got.put(json.loads(s)))
    loop.submit(bad)
    assert "error" in got.get(timeout=10)
    loop.submit(line(1.0, LOOKING))
    assert got.get(timeout=10)["reason"] == "action_change"
    loop.close()
    assert loop.failed is None


@pytest.mark.parametrize("value, words", [("9" * 400, "400 digits"), ("9" * 5000, "unreadable state file")])
def test_huge_integer_in_the_state_file_fails_start_with_a_clear_error(export, tmp_path, value, words):
    sf = tmp_path / "state.json"
    rt = Runtime.open(export, state_file=sf)
    rt.handle_line(line(0.0, event="task_start"))
    rt.handle_line(line(0.1, DETECTED, event="task_end"))
    d = json.loads(sf.read_text())
    sf.write_text(json.dumps(d).replace(json.dumps(d["log_belief"]), "[" + value + "]"))
    r = subprocess.run(CLI + [str(export), "--sync", "--state-file", str(sf)], input="", capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and str(sf) in r.stderr and words in r.stderr and "Traceback" not in r.stderr


# --------------------------------------------------------------------------- 3. runtime failures surface


def test_decision_thread_failure_gives_a_fatal_line_and_ends_the_stream(export):
    rt = Runtime.open(export)

    def broken(*a, **kw):
        raise ZeroDivisionError("boom")

    rt.agent.decide = broken
    got = []
    more_input = threading.Event()

    def lines():  # input that would wait forever after its first line (a robot that keeps the pipe open)
        yield line(0.0, DETECTED)
        more_input.wait(30)

    t0 = time.monotonic()
    with pytest.raises(RuntimeFailure, match="boom"):
        run_stream(rt, lines(), got.append)
    more_input.set()
    assert time.monotonic() - t0 < 10
    assert len(got) == 1 and json.loads(got[0])["fatal"] is True and "boom" in json.loads(got[0])["error"]


def test_cli_exits_nonzero_after_a_runtime_failure(export, monkeypatch, capsys):
    from fabric_jax.runtime import cli
    from fabric_jax.runtime.core import FabricAgent

    def broken(self, *a, **kw):
        raise ZeroDivisionError("boom")

    monkeypatch.setattr(FabricAgent, "decide", broken)

    class Stdin:
        buffer = io.BytesIO((line(0.0, DETECTED) + "\n").encode())

    monkeypatch.setattr(sys, "stdin", Stdin)
    assert cli.main([str(export)]) == 3
    cap = capsys.readouterr()
    assert json.loads(cap.out.splitlines()[-1])["fatal"] is True and "runtime failure" in cap.err


def test_a_failing_socket_session_gets_a_fatal_line_and_the_others_keep_deciding(export, monkeypatch):
    from fabric_jax.runtime.core import FabricAgent

    real = FabricAgent.decide

    def sometimes_broken(self, obs, *a, **kw):
        if obs[OBSERVABLES.index("grasp_attempt")]:
            raise ZeroDivisionError("boom")
        return real(self, obs, *a, **kw)

    monkeypatch.setattr(FabricAgent, "decide", sometimes_broken)
    rt = Runtime.open(export)
    logged = []
    th, port = start_server(rt, max_connections=2, log=logged.append)
    a, b = Client(port), Client(port)
    a.send(line(0.0, GRASP))
    fatal = a.read()
    assert fatal["fatal"] is True and "boom" in fatal["error"] and a.f.readline() == b""
    assert first_decision(b)["reason"] == "first_observation"
    b.send(line(1.0, LOOKING))
    assert b.read()["reason"] == "action_change"
    a.close()
    b.close()
    th.join(10)
    assert not th.is_alive() and any("client 1" in m and "boom" in m for m in logged)


def test_state_path_is_checked_at_start(export, tmp_path):
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")
    r = subprocess.run(CLI + [str(export), "--sync", "--state-file", str(blocker / "state.json")],
                       input=line(0.0, DETECTED), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot write the state file" in r.stderr and str(blocker) in r.stderr
    assert r.stdout == ""


def test_state_file_that_becomes_unwritable_is_recovered_with_a_warning(export, tmp_path):
    d = tmp_path / "state"
    rt = Runtime.open(export, state_file=d / "s.json")
    d.rmdir() if d.exists() else None
    d.write_text("now a file")  # every write under it fails from now on
    rt.handle_line(line(0.0, event="task_start"))
    out = rt.handle_line(line(0.1, DETECTED, event="task_end"))
    assert out[-1]["event"] == "task_end" and "type belief not saved" in out[-1]["warning"]
    assert rt.agent.tasks_completed == 1
    d.unlink()
    d.mkdir()
    rt.handle_line(line(1.0, event="task_start"))
    assert rt.handle_line(line(1.1, DETECTED))[0]["reason"] == "first_observation"  # still deciding
    out = rt.handle_line(line(1.2, DETECTED, event="task_end"))
    assert "warning" not in out[-1] and json.loads((d / "s.json").read_text())["tasks_completed"] == 2


# --------------------------------------------------------------------------- 4. timestamp jumps


@pytest.mark.parametrize("jump", [30_000.0, 1.7e9])
def test_timestamp_jump_gives_one_overdue_timeout(export, jump):
    rt = Runtime.open(export)
    rt.handle_line(line(0.0, DETECTED))
    t0 = time.perf_counter()
    out = rt.handle_line(line(jump, DETECTED))
    assert time.perf_counter() - t0 < 1.0
    assert [o["reason"] for o in out] == ["timeout"] and out[0]["t"] == pytest.approx(jump, abs=3.0)
    assert rt.handle_line(line(jump + 0.1, DETECTED)) == []  # the clock restarted from the overdue timeout


def test_replayed_jump_gives_one_decision(export, tmp_path):
    rec = tmp_path / "jump.mcap"
    with McapRecorder(rec) as r:
        for t in (0.0, 0.1, 30_000.0, 1.7e9):
            r.write("observations", {"t": t, "obs": DETECTED}, t)
    rt = Runtime.open(export)
    assert kinds(replay(rt, rec)) == ["first_observation", "timeout", "timeout"]


# --------------------------------------------------------------------------- 5. silence and huge lines


def test_silent_client_does_not_block_others_and_idle_timeout_closes_it(export):
    rt = Runtime.open(export)
    th, port = start_server(rt, max_connections=3, idle_timeout=1.0)
    silent = Client(port)
    other = Client(port)
    assert first_decision(other)["reason"] == "first_observation"  # served while the first client says nothing
    t0 = time.monotonic()
    assert "no input for 1 s" in silent.read()["error"]
    assert silent.f.readline() == b"" and time.monotonic() - t0 < 5
    other.close()
    third = Client(port)
    assert first_decision(third)["reason"] == "first_observation"
    third.close()
    silent.close()
    th.join(10)
    assert not th.is_alive()


def test_clients_beyond_max_clients_are_told_and_closed(export):
    rt = Runtime.open(export)
    th, port = start_server(rt, max_connections=2, max_clients=1)
    a = Client(port)
    assert first_decision(a)["reason"] == "first_observation"
    b = Client(port)
    assert "too many clients" in b.read()["error"] and b.f.readline() == b""
    a.close()
    b.close()
    th.join(10)
    assert not th.is_alive()


def test_read_lines_cuts_a_100_mb_line_without_holding_it():
    chunk = b"x" * 65536
    n_chunks = 100 * 2**20 // len(chunk)

    def chunks():
        for _ in range(n_chunks):
            yield chunk
        yield b'\n{"t": 1}\nlast'

    it = chunks()
    with traced_peak() as peak:
        out = list(read_lines(lambda: next(it, b"")))
    assert len(out) == 3 and isinstance(out[0], LineTooLong) and out[1:] == [b'{"t": 1}', b"last"]
    assert out[0].n_bytes > 4 * MAX_LINE
    assert peak[0] < 4 * 2**20  # 100 MB went through, about one cut line's worth was held


def test_huge_line_over_the_socket_is_cut_and_the_next_line_served(export):
    rt = Runtime.open(export)
    th, port = start_server(rt, max_connections=1)
    c = Client(port)
    block = b"7" * 2**20
    for _ in range(8):  # 8 MB without a newline
        c.s.sendall(block)
    c.send("", line(0.0, DETECTED))
    err = c.read()
    assert f"more than {MAX_LINE} characters" in err["error"]
    assert c.read()["reason"] == "first_observation"
    c.close()
    th.join(10)
    assert not th.is_alive()


# --------------------------------------------------------------------------- 6. recordings, targets, ports


@pytest.mark.parametrize("content, words", [(b"", "empty file"), (b"garbage" * 100, "not a readable MCAP"),
                                            (None, "not a readable MCAP"), ("missing", "No such file")])
def test_replay_of_a_bad_recording_is_a_clear_error(export, tmp_path, content, words):
    src = tmp_path / "in.mcap"
    if content is None:  # truncated: a real recording cut in half
        good = tmp_path / "good.mcap"
        with McapRecorder(good) as r:
            for i in range(500):
                r.write("observations", {"t": i * 0.1, "obs": DETECTED}, i * 0.1)
        src.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    elif content != "missing":
        src.write_bytes(content)
    r = subprocess.run(CLI + [str(export), "--replay", str(src), "--out", str(tmp_path / "out.mcap")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and str(src) in r.stderr and words in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "out.mcap").exists()
    with pytest.raises(RecordingError, match="in.mcap"):
        list(read_messages(src))


def test_replay_refuses_to_overwrite_its_input(export, tmp_path):
    src = tmp_path / "x.mcap"
    with McapRecorder(src) as r:
        r.write("observations", {"t": 0.0, "obs": DETECTED}, 0.0)
    before = src.read_bytes()
    for out in (src, tmp_path / "." / "x.mcap"):
        r = subprocess.run(CLI + [str(export), "--replay", str(src), "--out", str(out)], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 2 and "refusing to overwrite" in r.stderr
    assert src.read_bytes() == before


def test_record_to_a_full_or_unwritable_target_fails_at_start(export, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for target in ("/dev/full", str(blocker / "r.mcap")):
        r = subprocess.run(CLI + [str(export), "--sync", "--record", target], input=line(0.0, DETECTED),
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and f"cannot record to {target}" in r.stderr and r.stdout == ""


def test_recording_that_fails_mid_run_ends_the_run_with_a_fatal_line_and_exit_3(export, tmp_path):
    # a disk filling up mid-run, as a file-size limit: nothing is recorded silently wrong, the run stops
    runner = ("import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
              "resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000)); "
              "from fabric_jax.runtime.cli import main; sys.exit(main(sys.argv[1:]))")
    rec = tmp_path / "r.mcap"
    lines = "".join(line(0.1 * i, [True, bool(i % 2)] + [False] * (N - 2)) + "\n" for i in range(5000))
    r = subprocess.run([sys.executable, "-c", runner, str(export), "--sync", "--record", str(rec)], input=lines,
                       capture_output=True, text=True, timeout=120)
    outs = [json.loads(x) for x in r.stdout.splitlines()]
    assert r.returncode == 3 and f"cannot write the recording {rec}" in r.stderr and "Traceback" not in r.stderr
    assert outs[-1]["fatal"] is True and 0 < len(outs) - 1 < 5000


@pytest.mark.parametrize("port, words", [("99999", "99999 is not a TCP port"), ("-1", "not a TCP port"),
                                         ("http", "not a port number")])
def test_bad_socket_port_is_a_clear_error(export, port, words):
    r = subprocess.run(CLI + [str(export), "--socket", port], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr


def test_port_in_use_is_a_clear_error(export):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run(CLI + [str(export), "--socket", str(port)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f"cannot listen on 127.0.0.1:{port}" in r.stderr


def test_recording_of_concurrent_sessions_replays_per_session(export, tmp_path):
    rec = tmp_path / "sessions.mcap"
    rt = Runtime.open(export, record=rec)
    th, port = start_server(rt, max_connections=2, realtime=False)
    a, b = Client(port), Client(port)
    live = {0: [], 1: []}
    script = [line(0.0, event="task_start"), line(0.1, DETECTED), line(0.5, LOOKING), line(5.0, LOOKING),
              line(5.2, DETECTED, event="task_end")]
    for ln in script:  # interleaved: the same timestamps from two clients, each in its own session
        for k, c in enumerate((a, b)):
            c.send(ln)
            n = {0: 1, 1: 1, 2: 1, 3: 1, 4: 2}[script.index(ln)]
            live[k] += [c.read() for _ in range(n)]
    a.close()
    b.close()
    th.join(10)
    rt.close()
    sessions = {json.loads(m)["session"] for m in read_messages(rec, TOPICS["decisions"])}
    assert sessions == {1, 2}
    rt2 = Runtime.open(export)
    outs = list(iter_replay(rt2, rec))
    strip = lambda os_: [{k: v for k, v in o.items() if k != "latency_ms"} for o in os_]  # noqa: E731
    assert sorted(map(json.dumps, strip(outs))) == sorted(map(json.dumps, strip(live[0] + live[1])))


# --------------------------------------------------------------------------- fuzz


def _fuzz_line(rng, clock):
    k = int(rng.integers(12))
    clock[0] += float(rng.exponential(0.5))
    if rng.random() < 0.02:  # timestamp jumps: pause, relative -> epoch time
        clock[0] += float(rng.choice([3e4, 1.7e9, 1e12]))
    obs = [bool(x) for x in rng.random(N) < 0.3]
    t = clock[0]
    if k < 4:
        return line(t, obs)
    if k == 4:
        return line(t, obs, event=["task_start", "task_end"][int(rng.integers(2))])
    if k == 5:
        return line(t, obs, moving=bool(rng.integers(2)))
    if k == 6:  # huge integers, as t or anywhere
        digits = "9" * int(rng.choice([20, 400, 4301, 6000]))
        return ['{"t": %s, "obs": []}' % digits, '{"t": %r, "obs": [%s]}' % (t, digits),
                '{"t": %r, "moving": %s}' % (t, digits)][int(rng.integers(3))]
    if k == 7:  # deep nesting
        d = int(rng.choice([50, 900, 5000, 50_000]))
        return ['{"t": %r, "obs": %s%s}' % (t, "[" * d, "]" * d), "{" * d][int(rng.integers(2))]
    if k == 8:
        return bytes(rng.integers(0, 256, int(rng.integers(0, 60)), dtype=np.uint8)).replace(b"\n", b" ")
    if k == 9:
        return line(t - float(rng.uniform(0, 10)), obs)  # backwards
    if k == 10:
        return json.dumps({"t": [t, None, "x", True, {}, 1e308 * 10][int(rng.integers(6))], "obs": obs})
    return line(t, [True] * int(rng.integers(0, 20)))


def test_fuzz_ten_thousand_nasty_lines_never_kill_the_cli_and_memory_stays_bounded(export, tmp_path):
    rng = np.random.default_rng(1)
    clock = [0.0]
    raw = [ln if isinstance(ln, bytes) else ln.encode() for ln in (_fuzz_line(rng, clock) for _ in range(10_000))]
    blob = b"\n".join(raw) + b"\n"
    runner = ("import resource, sys; from fabric_jax.runtime.cli import main; rc = main(sys.argv[1:]); "
              "sys.stderr.write('MAXRSS_KB %d\\n' % resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(rc)")

    def run(data):
        r = subprocess.run([sys.executable, "-c", runner, str(export), "--sync"], input=data, capture_output=True,
                           timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        rss = int(r.stderr.decode().split("MAXRSS_KB ")[1].split()[0])
        return [json.loads(x) for x in r.stdout.splitlines()], rss

    small, rss0 = run(b"\n".join(raw[:50]) + b"\n")
    outs, rss = run(blob)
    n_err = sum("error" in o for o in outs)
    n_dec = sum("action" in o for o in outs)
    assert not any(o.get("fatal") for o in outs)
    assert n_err > 3000 and n_dec > 500
    assert len(outs) <= 3 * len(raw)  # one overdue timeout at most per line: no burst after a jump
    assert rss - rss0 < 60 * 1024, (rss0, rss)  # KB


def test_socket_server_stopped_by_sigterm_finishes_its_recording(export, tmp_path):
    rec = tmp_path / "live.mcap"
    p = subprocess.Popen(CLI + [str(export), "--socket", "0", "--record", str(rec)], stderr=subprocess.PIPE,
                         stdout=subprocess.DEVNULL, text=True)
    try:
        port = int(p.stderr.readline().rsplit(":", 1)[1])
        c = Client(port)
        d = first_decision(c)
        p.terminate()
        assert p.wait(20) == 0
        c.close()
    finally:
        if p.poll() is None:
            p.kill()
    decisions = [json.loads(m) for m in read_messages(rec, TOPICS["decisions"])]
    assert [(x["t"], x["action"], x["session"]) for x in decisions] == [(d["t"], d["action"], 1)]
