"""fabric-runtime: run an export on JSON lines from stdin or a localhost socket, or replay an MCAP.

    python -m fabric_jax.runtime EXPORT_DIR [--socket PORT] [--replay IN.mcap --out OUT.mcap]
                                 [--state-file F] [--lookahead] [--record R.mcap] [--sync]

Input: one JSON object per line, {"t": seconds, "obs": [9 booleans]} with optional
"event": "task_start" | "task_end" and "moving": bool (see ``fabric_jax.runtime.protocol``).
Output: one JSON object per line: a decision {"t", "action", "reason", "latency_ms", "policy",
"task", "step"}, an event {"t", "event", "policy"/"type_belief", ...}, or {"error": "..."} for
a refused line (the runtime keeps running, its state unchanged). Every decision, with its
belief, type belief and latency, is recorded to the MCAP file given by --record (--out in
replay mode). --sync answers each line at once with timeouts simulated from the timestamps
(deterministic; for piped recordings); the default is real time (wall-clock timeouts, a
decision queue). Socket clients are served concurrently, each in its own session (its own
clock, trigger and task; the type belief, state file and recording shared).

Exit status: 0; 2 for bad arguments or anything found at start (an export or state file that
cannot be loaded, a state path or recording target that cannot be written, a replay input that
is not a readable MCAP recording, --out naming the replay input, a port that cannot be used);
3 if the runtime fails while running (after a {"error": ..., "fatal": true} line).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from pathlib import Path

__all__ = ["main", "build_parser"]


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{v} is not a TCP port (0-65535; 0 picks a free one)")
    return v


def _same_file(a, b) -> bool:
    a, b = Path(a), Path(b)
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fabric-runtime", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("export_dir", help="export directory (fabric_jax.artifacts)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--socket", type=_port, metavar="PORT", help="serve on 127.0.0.1:PORT instead of stdin (0: any free port)")
    src.add_argument("--replay", metavar="IN.mcap", help="replay the recording's /fabric/observations channel")
    p.add_argument("--out", metavar="OUT.mcap", help="replay: where the decisions are written")
    p.add_argument("--record", metavar="R.mcap", help="record observations and decisions to this MCAP file")
    p.add_argument("--state-file", metavar="F", help="type-belief state file (read at start, written after each task)")
    p.add_argument("--lookahead", action="store_true", help="online lookahead instead of policy lookup")
    p.add_argument("--budget-ms", type=float, default=30.0, help="lookahead time budget per decision (ms, default 30)")
    p.add_argument("--method", default="ei", help="ABPS selection heuristic: ei, pi, greedy, ucb, thompson (default ei)")
    p.add_argument("--timeout", type=float, default=3.0, help="decision timeout without a trigger (s, default 3)")
    p.add_argument("--sync", action="store_true", help="answer each line at once, timeouts from timestamps")
    p.add_argument("--seed", type=int, default=0, help="seed of the Thompson-sampling selection")
    p.add_argument("--max-clients", type=int, default=64, help="socket: clients served at once (default 64)")
    p.add_argument("--idle-timeout", type=float, default=None, metavar="S",
                   help="socket: close a client silent for S seconds (default: never)")
    return p


def _say(msg: str) -> None:
    print(f"fabric-runtime: {msg}", file=sys.stderr, flush=True)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from fabric_jax.artifacts.export import ArtifactError
    from fabric_jax.runtime.protocol import read_lines
    from fabric_jax.runtime.recorder import RecordingError, read_messages
    from fabric_jax.runtime.session import Runtime, RuntimeFailure, _dump, iter_replay, run_stream, serve_socket

    if args.replay and not args.out:
        _say("--replay needs --out OUT.mcap")
        return 2
    if args.out and not args.replay:
        _say("--out is for --replay; record a live run with --record")
        return 2
    if not args.timeout > 0 or not args.budget_ms > 0:
        _say("--timeout and --budget-ms must be > 0")
        return 2
    if args.max_clients < 1 or (args.idle_timeout is not None and not args.idle_timeout > 0):
        _say("--max-clients must be >= 1 and --idle-timeout > 0")
        return 2
    record = args.out if args.replay else args.record
    protected = [("--replay", args.replay), ("--state-file", args.state_file)]
    for flag, path in protected:
        if record and path and _same_file(record, path):
            _say(f"{'--out' if args.replay else '--record'} {record} is the {flag} file; refusing to overwrite it")
            return 2
    export_dir = Path(args.export_dir)
    if record and export_dir.is_dir() and any(_same_file(record, f) for f in export_dir.iterdir()):
        _say(f"{'--out' if args.replay else '--record'} {record} is a file of the export; refusing to overwrite it")
        return 2
    if args.replay:
        try:
            next(iter(read_messages(args.replay)), None)  # a missing, empty, garbage or truncated file fails here
        except RecordingError as e:
            _say(str(e))
            return 2
    try:
        rt = Runtime.open(args.export_dir, state_file=args.state_file, lookahead=args.lookahead,
                          lookahead_budget_s=args.budget_ms / 1e3, method=args.method, timeout=args.timeout,
                          record=record, seed=args.seed)
    except (ArtifactError, RecordingError, ValueError) as e:
        _say(str(e))
        return 2
    status = 0

    def stop(signum, frame):  # SIGTERM (e.g. a service stop) ends like Ctrl-C: the recording is finished
        raise KeyboardInterrupt

    in_main = threading.current_thread() is threading.main_thread()
    old_term = signal.signal(signal.SIGTERM, stop) if in_main else None
    try:
        if args.replay:
            for out in iter_replay(rt, args.replay):
                print(_dump(out), flush=False)
            sys.stdout.flush()
        elif args.socket is not None:
            try:
                serve_socket(rt, args.socket, ready=lambda port: _say(f"listening on 127.0.0.1:{port}"),
                             realtime=not args.sync, max_clients=args.max_clients, idle_timeout=args.idle_timeout,
                             log=_say)
            except OSError as e:
                _say(f"cannot listen on 127.0.0.1:{args.socket}: {e.strerror or e}")
                status = 2
        else:
            run_stream(rt, read_lines(lambda: sys.stdin.buffer.read1(65536)), realtime=not args.sync)
    except KeyboardInterrupt:
        pass
    except RecordingError as e:
        print(_dump({"error": str(e), "fatal": True}), flush=True)
        _say(str(e))
        status = 2 if args.replay else 3
    except RuntimeFailure as e:
        _say(f"runtime failure: {e}")
        status = 3
    except Exception as e:  # noqa: BLE001 -- e.g. replay: a failure of the runtime, not of a line
        print(_dump({"error": f"runtime failure: {type(e).__name__}: {e}", "fatal": True}), flush=True)
        _say(f"runtime failure: {type(e).__name__}: {e}")
        status = 3
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, old_term)
        try:
            rt.close()
        except RecordingError as e:
            _say(str(e))
            status = status or 3
    return status


if __name__ == "__main__":
    sys.exit(main())
