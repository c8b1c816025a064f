"""Soak benchmark: the socket runtime under many concurrent clients for a minute.

    python benchmarks/bench_soak.py [--clients 20] [--rate 10] [--seconds 60] [--export DIR]
                                    [--no-record] [--out results.json]

One ``python -m fabric_jax.runtime EXPORT --socket 0`` process (real-time mode, with
--state-file and, unless --no-record, --record into a temporary directory) on 127.0.0.1;
--clients client threads connect at once, each sends task_start, then --rate observations per
second for --seconds (the recognised action changes every time, so each observation is a
decision request), with task_end/task_start every 10 s, and reads its answers. Without
--export a synthetic export of the user-study sizes is used (20 policies of 200 alpha vectors,
12 states, 5 actions, 14 observation classes, 16 types).

Reported: decisions per client (min/median/max) against observations sent, requests that a
newer observation superseded in the queue (latest wins), errors; end-to-end latency (line sent
-> its decision read, per client, all clients pooled) p50/p99/max and the runtime's own
compute latency (``latency_ms``); the server's resident memory (after the clients connected,
peak, end, sampled over the run) and CPU time; the machine's load average (on a shared CPU
latency includes waiting).
Loopback only; every wait is bounded.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def make_export(d: Path) -> Path:
    from fabric_jax.artifacts import export_artifacts
    from fabric_jax.runtime.synthetic import random_abps, random_coding, random_library_entry

    rng = np.random.default_rng(0)
    lib = [random_library_entry(rng, f"pi{i:02d}", n_vectors=200) for i in range(20)]
    return export_artifacts(d / "export", library=lib, abps=random_abps(rng, [n for n, _, _ in lib], 16),
                            coding=random_coding(), config={"benchmark": "soak"})


def rss_kb(pid: int) -> int:
    for ln in Path(f"/proc/{pid}/status").read_text().splitlines():
        if ln.startswith("VmRSS:"):
            return int(ln.split()[1])
    return 0


def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def pct(xs, q):
    return round(float(np.percentile(np.asarray(xs), q)), 3) if len(xs) else None


def obs_vectors(rng, n):
    """Observations whose recognised-action bits change every step; no warnings or tray bits."""
    prev = None
    for _ in range(n):
        while True:
            v = [bool(x) for x in rng.random(9) < 0.3]
            v[3] = v[5] = v[6] = v[7] = v[8] = False
            if v != prev:
                break
        prev = v
        yield v


def client(port, k, rate, seconds, task_s, start_at, res):
    """One robot: task_start, rate obs/s for seconds (task cycle every task_s), then task_end; answers matched by t."""
    rng = np.random.default_rng(100 + k)
    sent, got, errors, lat_ms, compute_ms = {}, {}, [], [], []
    s = socket.create_connection(("127.0.0.1", port), timeout=30)
    f = s.makefile("rb")
    n = int(rate * seconds)
    events = {"task_start": 0, "task_end": 0}

    def reader():
        for raw in f:
            o = json.loads(raw)
            now = time.perf_counter()
            if "action" in o:
                got[o["t"]] = now
                compute_ms.append(o["latency_ms"])
                if o["t"] in sent:
                    lat_ms.append((now - sent[o["t"]]) * 1e3)
            elif "event" in o:
                events[o["event"]] += 1
            else:
                errors.append(o)

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    while time.perf_counter() < start_at:
        time.sleep(0.001)
    t0 = time.perf_counter()
    s.sendall(b'{"t": 0.0, "event": "task_start"}\n')
    lateness, n_end = [], 1  # the last task_end below
    for i, v in enumerate(obs_vectors(rng, n)):
        due = t0 + (i + 1) / rate
        while (d := due - time.perf_counter()) > 0:
            time.sleep(d)
        lateness.append((time.perf_counter() - due) * 1e3)
        t = round((i + 1) / rate, 6)
        msg = {"t": t, "obs": v}
        if i > 0 and (i % int(task_s * rate)) == 0:
            s.sendall((json.dumps({"t": t, "event": "task_end"}) + "\n").encode())
            n_end += 1
            msg["event"] = "task_start"
        sent[t] = time.perf_counter()
        s.sendall((json.dumps(msg) + "\n").encode())
    s.sendall((json.dumps({"t": round(n / rate + 0.05, 6), "event": "task_end"}) + "\n").encode())
    deadline = time.perf_counter() + 20
    while events["task_end"] < n_end and time.perf_counter() < deadline:
        time.sleep(0.01)
    s.shutdown(socket.SHUT_WR)
    th.join(20)
    s.close()
    res[k] = {"sent": n, "decisions": len(got), "answered": sum(t in got for t in sent), "errors": errors,
              "lat_ms": lat_ms, "compute_ms": compute_ms, "events": events, "send_late_ms_p99": pct(lateness, 99)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--rate", type=float, default=10.0, help="observations per second per client")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--task-seconds", type=float, default=10.0)
    ap.add_argument("--export", type=Path)
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    if not (1 <= args.clients <= 200 and 0 < args.rate <= 100 and 0 < args.seconds <= 3600):
        ap.error("--clients 1..200, --rate 0..100, --seconds 0..3600")

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        export = args.export or make_export(tmp)
        cmd = [sys.executable, "-m", "fabric_jax.runtime", str(export), "--socket", "0", "--state-file",
               str(tmp / "state.json")] + ([] if args.no_record else ["--record", str(tmp / "soak.mcap")])
        proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=ROOT)
        try:
            first = proc.stderr.readline()
            if "listening on 127.0.0.1:" not in first:
                raise SystemExit(f"server did not start: {first}{proc.stderr.read()}")
            port = int(first.rsplit(":", 1)[1])
            threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()  # drain its log
            res = {}
            start_at = time.perf_counter() + 1.0
            ths = [threading.Thread(target=client, args=(port, k, args.rate, args.seconds, args.task_seconds,
                                                        start_at, res), daemon=True) for k in range(args.clients)]
            for th in ths:
                th.start()
            time.sleep(1.5)
            rss0, cpu0, peak = rss_kb(proc.pid), cpu_s(proc.pid), 0
            t_run = time.perf_counter()
            timeline, next_sample = [], t_run
            while any(th.is_alive() for th in ths) and time.perf_counter() - t_run < args.seconds + 60:
                r = rss_kb(proc.pid)
                peak = max(peak, r)
                if time.perf_counter() >= next_sample:
                    timeline.append(round(r / 1024, 1))
                    next_sample += max(args.seconds / 6, 1.0)
                time.sleep(0.5)
            rss1, cpu1 = rss_kb(proc.pid), cpu_s(proc.pid)
            wall = time.perf_counter() - t_run
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        if len(res) != args.clients:
            raise SystemExit(f"only {len(res)} of {args.clients} clients finished")
        rec_mb = None if args.no_record else round((tmp / "soak.mcap").stat().st_size / 2**20, 2) \
            if (tmp / "soak.mcap").exists() else None

    dec = [r["decisions"] for r in res.values()]
    lat = [x for r in res.values() for x in r["lat_ms"]]
    comp = [x for r in res.values() for x in r["compute_ms"]]
    out = {
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "command": "python benchmarks/bench_soak.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
        "cpu_model": next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                           if ln.startswith("model name")), None),
        "loadavg_end": os.getloadavg(),
        "clients": args.clients, "rate_hz": args.rate, "seconds": args.seconds, "record": not args.no_record,
        "observations_sent_per_client": res[0]["sent"],
        "decisions_per_client": {"min": min(dec), "median": float(np.median(dec)), "max": max(dec)},
        "requests_superseded": sum(r["sent"] - r["answered"] for r in res.values()),
        "errors": sum(len(r["errors"]) for r in res.values()),
        "task_events_per_client_min": {e: min(r["events"][e] for r in res.values()) for e in ("task_start", "task_end")},
        "latency_end_to_end_ms": {"n": len(lat), "p50": pct(lat, 50), "p99": pct(lat, 99), "max": round(max(lat), 3)},
        "latency_compute_ms": {"p50": pct(comp, 50), "p99": pct(comp, 99)},
        "client_send_lateness_p99_ms": max(r["send_late_ms_p99"] for r in res.values()),
        "server_rss_mb": {"after_connect": round(rss0 / 1024, 1), "peak": round(peak / 1024, 1),
                          "end": round(rss1 / 1024, 1), "timeline": timeline},
        "server_cpu_s": round(cpu1 - cpu0, 2), "wall_s": round(wall, 1), "recording_mb": rec_mb,
    }
    if out["errors"]:
        out["first_errors"] = [e for r in res.values() for e in r["errors"]][:3]
    print(json.dumps(out, indent=1))
    if args.out:
        args.out.write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
