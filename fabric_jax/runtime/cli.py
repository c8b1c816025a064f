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
decision queue). Exit status: 0, or 2 for an export/state file that cannot be loaded.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fabric-runtime", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("export_dir", help="export directory (fabric_jax.artifacts)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--socket", type=int, metavar="PORT", help="serve on 127.0.0.1:PORT instead of stdin (0: any free port)")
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
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from fabric_jax.artifacts.export import ArtifactError
    from fabric_jax.runtime.session import Runtime, _dump, replay, run_stream, serve_socket

    if args.replay and not args.out:
        print("fabric-runtime: --replay needs --out OUT.mcap", file=sys.stderr)
        return 2
    if args.timeout <= 0 or args.budget_ms <= 0:
        print("fabric-runtime: --timeout and --budget-ms must be > 0", file=sys.stderr)
        return 2
    try:
        rt = Runtime.open(args.export_dir, state_file=args.state_file, lookahead=args.lookahead,
                          lookahead_budget_s=args.budget_ms / 1e3, method=args.method, timeout=args.timeout,
                          record=args.out if args.replay else args.record, seed=args.seed)
    except (ArtifactError, ValueError) as e:
        print(f"fabric-runtime: {e}", file=sys.stderr)
        return 2
    try:
        if args.replay:
            for out in replay(rt, args.replay):
                print(_dump(out))
        elif args.socket is not None:
            def ready(port):
                print(f"fabric-runtime: listening on 127.0.0.1:{port}", file=sys.stderr, flush=True)
            serve_socket(rt, args.socket, ready=ready, realtime=not args.sync)
        else:
            run_stream(rt, sys.stdin, realtime=not args.sync)
    except KeyboardInterrupt:
        pass
    finally:
        rt.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
