"""Runtime interfaces: bad input, fuzzing, MCAP recording and replay, CLI, socket, real-time loop."""

import copy
import json
import queue
import socket
import subprocess
import sys
import threading

import numpy as np
import pytest

from fabric_jax.runtime import InputError, RealtimeLoop, Runtime, parse_line, replay, serve_socket
from fabric_jax.runtime.recorder import TOPICS, read_messages
from fabric_jax.runtime.synthetic import ACTIONS, OBSERVABLES, write_random_export

N = len(OBSERVABLES)
DETECTED = [True] + [False] * (N - 1)


def line(t, obs=None, **kw):
    d = {"t": t, **kw}
    if obs is not None:
        d["obs"] = obs
    return json.dumps(d)


def with_bit(name, base=DETECTED):
    v = list(base)
    v[OBSERVABLES.index(name)] = True
    return v


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    return write_random_export(tmp_path_factory.mktemp("rtio") / "export", seed=11)


def snapshot(rt):
    a = rt.agent
    return (rt.last_t, rt.trigger, a.task, a.policy_index, None if a.belief is None else a.belief.tolist(),
            list(a.codes), a.step, a.log_type_belief.tolist(), a.tasks_completed, a.last_action)


def test_import_is_small():
    code = ("import fabric_jax.runtime, sys; bad = [m for m in ('mujoco', 'mujoco.mjx', 'hydra', 'pandas', 'jax') "
            "if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_decisions_and_events_from_lines(export):
    rt = Runtime.open(export)
    out = rt.handle_line(line(0.0, event="task_start"))
    assert out[0]["event"] == "task_start" and out[0]["policy"] in rt.agent.art.names
    out = rt.handle_line(line(0.1, DETECTED))
    assert out[0]["reason"] == "first_observation" and out[0]["action"] in ACTIONS
    assert rt.handle_line(line(0.2, DETECTED)) == []
    out = rt.handle_line(line(3.5, DETECTED))  # the timeout due at 3.1 fires first, then nothing new
    assert [o["reason"] for o in out] == ["timeout"] and [o["t"] for o in out] == [3.1]
    out = rt.handle_line(line(10.0, DETECTED))  # due at 6.1 and 9.1: one overdue timeout, at the latest
    assert [o["reason"] for o in out] == ["timeout"] and [o["t"] for o in out] == [9.1]
    out = rt.handle_line(line(10.5, DETECTED, event="task_end"))
    assert out[-1]["event"] == "task_end" and out[-1]["steps"] == 3
    assert rt.handle_line("   ") == []


def test_warning_while_moving_gives_an_immediate_cancel(export):
    rt = Runtime.open(export)
    rt.handle_line(line(0.0, DETECTED, moving=True))
    out = rt.handle_line(line(0.1, with_bit("warning")))
    assert out[0]["action"] == "cancel" and out[0]["reason"] == "warning_cancel"
    assert rt.trigger.moving is False


@pytest.mark.parametrize(
    "bad, words",
    [
        ("this is not json", "not JSON"),
        ("[1, 2]", "JSON object"),
        (line(5.0, DETECTED[:-1]), "has 8 values, expected 9"),
        (line(5.0, [1] * N), "obs[0] is 1, expected true or false"),
        (line(5.0, ["true"] + DETECTED[1:]), "obs[0]"),
        (line(0.5, DETECTED), "timestamp goes backwards"),
        (line(5.0, DETECTED, extra=1), "unknown field(s) 'extra'"),
        (line(5.0), "missing field 'obs'"),
        (json.dumps({"obs": DETECTED}), "missing field 't'"),
        (line("soon", DETECTED), "field 't'"),
        ('{"t": NaN, "obs": []}', "field 't'"),
        (line(5.0, DETECTED, event="lunch"), "field 'event'"),
        (line(5.0, DETECTED, moving="yes"), "field 'moving'"),
        (line(5.0, "true"), "list of 9 booleans"),
        (b"\xff\xfe", "UTF-8"),
    ],
)
def test_bad_line_gets_an_error_and_leaves_the_state_unchanged(export, bad, words):
    rt = Runtime.open(export)
    rt.handle_line(line(0.0, event="task_start"))
    rt.handle_line(line(1.0, DETECTED))
    before = copy.deepcopy(snapshot(rt))
    out = rt.handle_line(bad)
    assert len(out) == 1 and words in out[0]["error"]
    assert snapshot(rt) == before
    assert rt.handle_line(line(1.5, with_bit("looking_around")))[0]["reason"] == "action_change"  # still running


def test_python_api_raises_input_error(export):
    rt = Runtime.open(export)
    rt.observe(1.0, DETECTED)
    with pytest.raises(InputError, match="backwards"):
        rt.observe(0.5, DETECTED)
    with pytest.raises(InputError, match="values"):
        rt.observe(2.0, DETECTED[:3])


def _random_line(rng, clock):
    k = rng.integers(10)
    clock[0] += float(rng.exponential(0.5))
    t = clock[0] - (float(rng.uniform(0, 5)) if rng.random() < 0.05 else 0.0)  # sometimes backwards
    obs = [bool(x) for x in rng.random(N) < 0.3]
    if k < 4:
        return line(t, obs)
    if k == 4:
        return line(t, obs, event=["task_start", "task_end"][rng.integers(2)])
    if k == 5:
        return line(t, obs, moving=bool(rng.integers(2)))
    if k == 6:  # wrong length
        return line(t, [True] * int(rng.integers(0, 20)))
    if k == 7:
        return json.dumps({str(rng.integers(5)): 1, "t": t})
    if k == 8:  # random bytes
        return bytes(rng.integers(0, 256, int(rng.integers(0, 40)), dtype=np.uint8))
    return line([t, None, "x", True, {}][rng.integers(5)], [[], obs, [None] * N, 1.5][rng.integers(4)])


def test_fuzz_ten_thousand_random_lines(export):
    rt = Runtime.open(export)
    rng = np.random.default_rng(0)
    n_dec = n_err = 0
    clock = [0.0]
    for _ in range(10_000):
        outs = rt.handle_line(_random_line(rng, clock))
        for o in outs:
            json.dumps(o, allow_nan=False)
            if "error" in o:
                n_err += 1
                assert isinstance(o["error"], str) and o["error"]
            elif "action" in o:
                n_dec += 1
                assert o["action"] in rt.agent.art.models[0].actions
            else:
                assert o["event"] in ("task_start", "task_end")
    assert n_dec > 100 and n_err > 1000


def test_parse_line_is_pure():
    msg = parse_line(line(1.0, DETECTED, event="task_end", moving=False), N, last_t=1.0)
    assert (msg.t, msg.obs, msg.event, msg.moving) == (1.0, tuple(DETECTED), "task_end", False)


def test_recording_and_replay_round_trip(export, tmp_path):
    rec = tmp_path / "live.mcap"
    rt = Runtime.open(export, record=rec)
    lines = [line(0.0, event="task_start"), line(0.1, DETECTED), "oops", line(0.5, with_bit("looking_around")),
             line(4.0, with_bit("looking_around")), line(4.2, with_bit("subtask_success")),
             line(5.0, DETECTED, event="task_end")]
    live = [o for ln in lines for o in rt.handle_line(ln)]
    rt.close()
    decisions = [json.loads(m) for m in read_messages(rec, TOPICS["decisions"])]
    assert [d["action"] for d in decisions] == [o["action"] for o in live if "action" in o]
    d0 = decisions[0]
    assert set(d0) >= {"t", "reason", "obs", "belief", "type_belief", "action", "latency_ms", "policy", "queue_ms"}
    assert abs(sum(d0["belief"]) - 1) < 1e-9
    assert len(list(read_messages(rec, TOPICS["errors"]))) == 1
    out = tmp_path / "replayed.mcap"
    rt2 = Runtime.open(export, record=out)
    replayed = replay(rt2, rec)
    rt2.close()
    strip = lambda os_: [{k: v for k, v in o.items() if k != "latency_ms"} for o in os_]  # noqa: E731
    assert strip(replayed) == strip([o for o in live if "error" not in o])
    assert [json.loads(m)["action"] for m in read_messages(out, TOPICS["decisions"])] == [d["action"] for d in decisions]


def test_cli_sync_stdin_and_bad_export(export, tmp_path):
    inp = "\n".join([line(0.0, event="task_start"), line(0.1, DETECTED), "nope", line(0.2, DETECTED, event="task_end")])
    sf = tmp_path / "state.json"
    r = subprocess.run([sys.executable, "-m", "fabric_jax.runtime", str(export), "--sync", "--state-file", str(sf),
                        "--record", str(tmp_path / "r.mcap")], input=inp, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    outs = [json.loads(x) for x in r.stdout.splitlines()]
    assert [next(k for k in ("event", "action", "error") if k in o) for o in outs] == ["event", "action", "error", "event"]
    assert json.loads(sf.read_text())["tasks_completed"] == 1
    r = subprocess.run([sys.executable, "-m", "fabric_jax.runtime", str(tmp_path / "missing")], input="",
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "export directory not found" in r.stderr


def test_cli_replay(export, tmp_path):
    rec = tmp_path / "in.mcap"
    rt = Runtime.open(export, record=rec)
    for ln in [line(0.0, DETECTED), line(0.3, with_bit("grasp_attempt"))]:
        rt.handle_line(ln)
    rt.close()
    out = tmp_path / "out.mcap"
    r = subprocess.run([sys.executable, "-m", "fabric_jax.runtime", str(export), "--replay", str(rec), "--out", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.splitlines()) == 2 == len(list(read_messages(out, TOPICS["decisions"])))


def test_socket_mode_on_localhost(export):
    rt = Runtime.open(export)
    ports = queue.Queue()
    th = threading.Thread(target=serve_socket, args=(rt, 0), kwargs={"max_connections": 1, "ready": ports.put,
                                                                       "realtime": False}, daemon=True)
    th.start()
    port = ports.get(timeout=10)
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s, s.makefile("rwb") as f:
        f.write((line(0.0, DETECTED) + "\n{bad\n").encode())
        f.flush()
        a, b = json.loads(f.readline()), json.loads(f.readline())
    th.join(10)
    assert a["reason"] == "first_observation" and "not JSON" in b["error"]
    assert not th.is_alive()
    with pytest.raises(ValueError, match="localhost only"):
        serve_socket(rt, 0, host="0.0.0.0")


def test_realtime_loop_fires_timeouts_from_the_clock_and_serialises_events(export):
    rt = Runtime.open(export, timeout=0.05)
    got = queue.Queue()
    loop = RealtimeLoop(rt, lambda s: got.put(json.loads(s)))
    loop.submit(line(0.0, event="task_start"))
    loop.submit(line(0.0, DETECTED))
    loop.submit("garbage")
    outs = [got.get(timeout=10) for _ in range(4)]  # task_start, first decision, the error, a timeout
    kinds = sorted(o.get("event") or o.get("reason") or "error" for o in outs)
    assert kinds == ["error", "first_observation", "task_start", "timeout"]
    loop.submit(line(0.01, DETECTED, event="task_end"))
    while "event" not in (o := got.get(timeout=10)):
        assert o.get("reason") == "timeout"
    assert o["event"] == "task_end"
    loop.close()
    assert not loop.worker.is_alive()
