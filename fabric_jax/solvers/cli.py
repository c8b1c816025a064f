"""``fabric-solve``: solve a ``.pomdp``/``.pomdpx`` model file and write a SARSOP ``.policy`` file.

Usage (like APPL's ``pomdpsol``; PATH may be ``generator:NAME[:key=value,...]``, a generated
benchmark such as ``generator:rock_sample:n=7,k=8``, solved from its sparse lists)::

    fabric-solve PATH [--time-limit S] [--clock wall|cpu] [--belief-points N] [--max-belief-points N]
                      [--out POLICY] [--memory-limit BYTES]
                      [--max-iter N] [--precision P] [--alphas K] [--seed N]
                      [--upper-delay K] [--upper-lookahead D] [--upper-search NODES [--upper-search-time S]]

Prints exactly one JSON line on stdout::

    {"model": ..., "lower": ..., "upper": ..., "gap": ..., "relative_gap": ..., "n_alpha": ..., "iterations": ...,
     "converged": ..., "seconds": ..., "compile_seconds": ..., "out": ..., "policy_verified": ...}

``lower``/``upper`` bound the optimal value at the model's ``b0``, ``gap`` is upper - lower and ``relative_gap``
(upper - lower) / |lower| (null where lower is 0); ``seconds`` is
the wall time of the solve (compilation included; ``compile_seconds`` is its
compilation part under ``--time-limit``, with the initial bounds (blind policies, FIB);
null otherwise); ``policy_verified`` says the written file was read back and gives the
same value at ``b0``. With ``--upper-search`` the line also has ``upper_search`` (the search's start and root
values, its tree's lower value, nodes, expansions, depth, seconds; ``upper`` is then the min of the solve's and
the search's). The default output is ``<model stem>.policy`` in the current directory.

Time limit: the limit counts the whole solve (compiles, initial bounds, iterations and
the policy's compaction; not reading the model or writing the policy file). The solver
iterates in chunks sized to end before it (at least one iteration, so a compile longer
than the limit overruns it by one iteration) and stops then, when the gap at ``b0`` is within
``--precision``, or after ``--max-iter`` iterations (default: no cap); it does not stop
on a stall: when the belief set (``--belief-points``, the initial capacity) is full and
the time left allows a compile, the set doubles (compiled beside the iterations). The
JSON line says how it ended through ``converged`` and ``iterations``. ``--clock cpu``
counts the limit in CPU seconds of the process (all its threads), as SARSOP's
``--timeout`` does, for comparisons on a shared machine; default wall seconds. Compilations
persist in ``$FABRIC_JAX_CACHE`` (default ~/.cache/fabric_jax/jax, shared with the pipelines;
empty: off), so a rerun on a model of the same shape skips them.

Memory: the backups are chunked so the estimated peak stays under ``--memory-limit``
(default half the device's memory); the estimate is printed on stderr before the solve,
and a model that cannot fit exits 2 with the estimate's terms instead of an XLA
out-of-memory crash (an out-of-memory error that still happens exits 1 with a message).

Exit codes: 0 solved; 2 bad input (unreadable or malformed model file, bad
option), the message on stderr names the file and line; 1 other failures.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

__all__ = ["main", "solve_file", "generated_model", "GENERATORS"]


GENERATORS = ("tag", "rock_sample", "random_sparse")


def generated_model(spec: str):
    """The model of a ``generator:NAME[:key=value,...]`` spec (NAME one of ``GENERATORS`` of
    ``fabric_jax.models.generators``; values int or float), e.g. ``generator:rock_sample:n=7,k=8``.
    RockSample and random sparse models are built as ``SparsePOMDP`` (no dense (A, S, S) tables)."""
    from fabric_jax.models import generators

    parts = spec.split(":", 2)
    if len(parts) < 2 or parts[0] != "generator" or parts[1] not in GENERATORS:
        raise ValueError(f"{spec!r}: expected generator:NAME[:key=value,...] with NAME one of {', '.join(GENERATORS)}")
    kw = {}
    for item in filter(None, (parts[2] if len(parts) > 2 else "").split(",")):
        key, eq, val = item.partition("=")
        if not eq:
            raise ValueError(f"{spec!r}: {item!r} is not key=value")
        try:
            kw[key.strip()] = int(val) if val.strip().lstrip("-").isdigit() else float(val)
        except ValueError:
            raise ValueError(f"{spec!r}: {key}={val!r} (expected a number)") from None
    if parts[1] != "tag":
        kw["sparse"] = True
    try:
        return getattr(generators, parts[1])(**kw)
    except TypeError as e:  # unknown keyword
        raise ValueError(f"{spec!r}: {e}") from None


#: ``--expansion auto`` uses the trial search from this many states up: on RockSample(5,7) (3,328 states), Tag (870)
#: and RockSample(7,8) (12,545) its lower bound beats the walkers' at 10 s and SARSOP's at 100 s (BENCHMARKS.md,
#: 2026-12-20); below it the walkers stay (on the 12-state A-POMDP their upper bound is the tighter one)
AUTO_TRIALS_STATES = 256


def auto_expansion(n_states: int) -> str:
    """``PBVIConfig.expansion`` that ``--expansion auto`` picks for a model of ``n_states`` states."""
    return "trials" if int(n_states) >= AUTO_TRIALS_STATES else "walkers"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fabric-solve",
        description="Solve a POMDP model file (.pomdp Cassandra or .pomdpx APPL) and write a SARSOP .policy file.",
    )
    from fabric_jax import __version__

    p.add_argument("--version", action="version", version=f"fabric-solve (fabric_jax) {__version__}")
    p.add_argument("path", metavar="PATH", help="model file (.pomdp or .pomdpx), or generator:NAME[:key=value,...] "
                                                "(NAME: tag, rock_sample, random_sparse; e.g. generator:rock_sample:n=7,k=8)")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="wall-clock limit for the solve, seconds, compilation included (default: none, run --max-iter "
                        "iterations)")
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                   help="what --time-limit counts: wall seconds (default) or CPU seconds of the process (all threads)")
    p.add_argument("--belief-points", type=int, default=256, metavar="N", help="belief-set capacity (default 256)")
    p.add_argument("--out", default=None, metavar="POLICY", help="output policy file (default: <model stem>.policy)")
    p.add_argument("--max-iter", type=int, default=None, metavar="N",
                   help="iteration cap (default 300; none under --time-limit)")
    p.add_argument("--precision", type=float, default=1e-3, metavar="P",
                   help="stop when upper - lower <= P * max(|lower|, |upper|) at b0 (default 1e-3)")
    p.add_argument("--alphas", type=int, default=None, metavar="K", help="cap on alpha vectors kept (default: all)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of belief expansion (default 0)")
    p.add_argument("--max-belief-points", type=int, default=None, metavar="N",
                   help="under --time-limit, the belief set doubles when full up to N (default: what the memory "
                        "limit and the time left allow; N = --belief-points: never)")
    p.add_argument("--expansion", choices=("auto", "walkers", "trials"), default="auto",
                   help="where iterations back up: walkers (the whole belief set, one step of each walker), trials "
                        "(HSVI/SARSOP-style deep trials from b0, backups along their paths, deepest first), or auto "
                        f"(default: trials for models of >= {AUTO_TRIALS_STATES} states, walkers below)")
    p.add_argument("--trials", type=int, default=None, metavar="N", help="trials side by side per iteration "
                   "(--expansion trials; default 2)")
    p.add_argument("--trial-depth", type=int, default=None, metavar="D", help="a trial's step cap (default 60)")
    p.add_argument("--trial-gap", type=float, default=None, metavar="F",
                   help="a trial's target gap at b0 as a fraction of the gap there (default 0.1), growing as 1/gamma^t")
    p.add_argument("--sweeps", type=int, default=None, metavar="N",
                   help="policy-graph evaluation sweeps per iteration (default 30)")
    p.add_argument("--upper-delay", choices=("auto", "1", "2", "3", "4"), default="auto",
                   help="informed upper bound: 1 the fast informed bound (the state told one step late), 2 also the "
                        "two-step delayed-state bound (tighter; a table of S (A Z)^2 values), 3 also the three-step one at b0 "
                        "and the corners (S (A Z)^3 values: the user study's 4.1e6, a minute on a CPU), 4 also the "
                        "four-step one there (S (A Z)^4 values: the user study's 2.9e8, about 4.4 GB to build and "
                        "minutes of a 2-core CPU; refused, with its size, where --memory-limit does not allow it), "
                        "auto (default: 2 for small dense models, e.g. the A-POMDPs, else 1)")
    p.add_argument("--upper-lookahead", type=int, choices=(0, 1, 2, 3), default=None, metavar="D",
                   help="the upper bound at b0 starts as the informed bound (FIB min the --upper-delay bounds) backed up "
                        "D times over the full tree below b0, (A Z)^D reads of that bound once (default 0; the user "
                        "study with --upper-delay 4 and D = 2: 4,900 reads)")
    p.add_argument("--upper-search", type=int, default=None, metavar="NODES",
                   help="after the solve, a best-first search of the belief tree below b0 with at most NODES nodes "
                        "(leaves read FIB and the --upper-delay tables; host numpy, about 25 MB a 1e5 nodes beside float64 "
                        "copies of the tables, 0.25 GB for --upper-delay 4 on the user study): the "
                        "reported upper bound is min(the solve's, the search's); not counted in --time-limit "
                        "(default 0: off)")
    p.add_argument("--upper-search-time", type=float, default=None, metavar="S",
                   help="the search's time cap, seconds of --clock (default: the node budget alone)")
    p.add_argument("--memory-limit", type=_bytes, default=None, metavar="BYTES",
                   help="peak memory the solve may use, e.g. 2GB, 512MiB, 1.5e9 (default: half the device's memory); "
                        "the backups are chunked to fit, and a model that cannot fit exits 2 before solving")
    return p


_UNITS = {"": 1, "b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12, "k": 2**10, "m": 2**20, "g": 2**30,
          "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}


def _bytes(text: str) -> int:
    """'2GB', '512MiB', '1.5e9' -> bytes (argparse type)."""
    import re

    m = re.fullmatch(r"\s*([0-9.]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", text)
    unit = m.group(2).lower() if m else None
    if not m or unit not in _UNITS:
        raise argparse.ArgumentTypeError(f"{text!r} (expected bytes such as 2GB, 512MiB or 1.5e9)")
    value = float(m.group(1)) * _UNITS[unit]
    if not value >= 1:
        raise argparse.ArgumentTypeError(f"{text!r} (expected a positive amount of memory)")
    return int(value)


def enable_compilation_cache() -> str | None:
    """Persist XLA compilations across runs in ``$FABRIC_JAX_CACHE`` (default ~/.cache/fabric_jax/jax, the
    pipelines' cache; empty: off), so a rerun of the same model shape skips its compiles. Returns the path."""
    import os

    path = os.environ.get("FABRIC_JAX_CACHE", str(Path.home() / ".cache" / "fabric_jax" / "jax"))
    if not path:
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path


def _finite(x: float):
    x = float(x)
    return x if math.isfinite(x) else None


def solve_file(path, *, time_limit=None, belief_points=256, max_iter=None, precision=1e-3, alphas=None, seed=0,
               memory_limit=None, max_belief_points=None, log=None, clock="wall", options=None, return_search=False):
    """Load ``path`` and solve it. Returns ``(model, policy, seconds, compile seconds or None)``;
    under ``time_limit`` compilation counts against the limit (and is reported apart), and the solve
    is anytime (``pbvi.solve_anytime``: no stall stop, the belief set grows when full, no iteration
    cap unless ``max_iter``). ``clock``: "wall" or "cpu" (process CPU seconds) for the limit. ``log`` (a callable)
    gets the memory estimate before the solve. ``options``: further ``PBVIConfig`` fields (e.g. expansion;
    ``upper_search``: the tree search after the solve, whose ``SearchResult`` is appended to the tuple with
    ``return_search``). Raises ``pbvi.MemoryLimitError`` when the model cannot fit ``memory_limit`` bytes."""
    import jax

    from fabric_jax.models.io import load_model
    from fabric_jax.models.pomdp import POMDP, SparsePOMDP
    from fabric_jax.solvers.pbvi import (PBVIConfig, batch_solver, check_solvable, plan_inputs, solve_anytime,
                                         solve_searched, solver_inputs)

    model = generated_model(str(path)) if str(path).startswith("generator:") else load_model(path)
    if not isinstance(model, (POMDP, SparsePOMDP)):
        raise ValueError(f"{path}: the file defines an {type(model).__name__} (no observations); "
                         "fabric-solve solves POMDPs")
    check_solvable(model)
    options = dict(options or {})
    if options.get("expansion") == "auto":
        options["expansion"] = auto_expansion(model.n_states)
        if log is not None:
            log(f"expansion: {options['expansion']} (auto, {model.n_states} states)")
    key = jax.random.PRNGKey(seed)
    if max_iter is None:
        max_iter = 300 if time_limit is None else 2**31 - 1
    cfg = PBVIConfig(n_beliefs=belief_points, n_alphas=alphas, max_iter=max_iter, tol=precision,
                     memory_limit=memory_limit, **(options or {}))
    inp = solver_inputs(model, cfg)
    plan = plan_inputs(cfg, inp)  # MemoryLimitError here, before any compile
    if plan.estimate > plan.limit:  # even the chunked solve would not fit: refuse instead of asking XLA
        from fabric_jax.solvers.pbvi import MemoryLimitError

        raise MemoryLimitError(f"estimated peak {plan.estimate / 2**20:.0f} MiB exceeds the {plan.limit / 2**20:.0f} MiB "
                               f"allowed ({belief_points} belief points, A={model.n_actions} S={model.n_states} "
                               f"Z={model.n_obs}): lower --belief-points or raise --memory-limit")
    if log:
        A, S, Z = model.n_actions, model.n_states, model.n_obs
        log(f"memory: estimated peak {plan.estimate / 2**20:.0f} MiB of {plan.limit / 2**20:.0f} MiB allowed "
            f"(A={A} S={S} Z={Z}, {belief_points} beliefs, T "
            f"{'dense' if not inp.sparse else 'sparse' if inp.T is not None else 'as lists only'}; chunks: "
            f"{plan.config.chunk} beliefs, {plan.config.upper_chunk} sawtooth successors)")
    t0 = time.perf_counter()
    tick = time.process_time if clock == "cpu" else time.perf_counter
    search = None
    if time_limit is None and cfg.upper_search:
        policy, search = solve_searched(inp, plan.config, key, clock=tick, log=log)
        compile_s = None
    elif time_limit is None:
        policy = jax.block_until_ready(batch_solver(plan.config, None)(inp, key))
        compile_s = None
    else:
        policy, info = solve_anytime(inp, cfg, key, float(time_limit), max_beliefs=max_belief_points, log=log,
                                     clock=tick)
        policy = jax.block_until_ready(policy)
        compile_s, search = info.compile_s, info.search
    if search is not None and log:
        log(f"upper search: {search.start:.4f} -> {search.upper:.4f} at b0 ({search.nodes} nodes, "
            f"{search.expansions} expansions, depth {search.max_depth}, {search.seconds:.1f} s)")
    if return_search:
        return model, policy.replace(action_names=tuple(model.actions)), time.perf_counter() - t0, compile_s, search
    return model, policy.replace(action_names=tuple(model.actions)), time.perf_counter() - t0, compile_s


def main(argv=None) -> int:
    """Entry point of ``fabric-solve``; returns the exit code."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as e:  # argparse: usage error (2, message on stderr) or --help (0)
        return int(e.code or 0)
    errors = []
    if args.time_limit is not None and not (args.time_limit > 0 and math.isfinite(args.time_limit)):
        errors.append(f"--time-limit {args.time_limit} (expected a positive number of seconds)")
    if args.max_belief_points is not None and args.max_belief_points < args.belief_points:
        errors.append(f"--max-belief-points {args.max_belief_points} (expected >= --belief-points "
                      f"{args.belief_points})")
    if args.belief_points < 1:
        errors.append(f"--belief-points {args.belief_points} (expected >= 1)")
    if args.max_iter is not None and args.max_iter < 0:
        errors.append(f"--max-iter {args.max_iter} (expected >= 0)")
    if not args.precision >= 0:
        errors.append(f"--precision {args.precision} (expected >= 0)")
    if args.alphas is not None and args.alphas < 1:
        errors.append(f"--alphas {args.alphas} (expected >= 1)")
    for flag, v in (("--trials", args.trials), ("--trial-depth", args.trial_depth)):
        if v is not None and v < 1:
            errors.append(f"{flag} {v} (expected >= 1)")
    if args.trial_gap is not None and not args.trial_gap > 0:
        errors.append(f"--trial-gap {args.trial_gap} (expected > 0)")
    if args.sweeps is not None and args.sweeps < 0:
        errors.append(f"--sweeps {args.sweeps} (expected >= 0)")
    if args.upper_search is not None and args.upper_search < 0:
        errors.append(f"--upper-search {args.upper_search} (expected a node budget >= 0; 0: off)")
    if args.upper_search_time is not None and not (args.upper_search_time > 0 and math.isfinite(args.upper_search_time)):
        errors.append(f"--upper-search-time {args.upper_search_time} (expected a positive number of seconds)")
    if args.upper_search_time is not None and not args.upper_search:
        errors.append(f"--upper-search-time {args.upper_search_time} needs --upper-search NODES (> 0)")
    if errors:
        for e in errors:
            print(f"fabric-solve: error: {e}", file=sys.stderr)
        return 2

    from fabric_jax.models.pomdp import ModelError
    from fabric_jax.solvers.pbvi import MemoryLimitError

    try:
        from fabric_jax.models.io import ModelFormatError
    except ImportError:  # pragma: no cover - io always defines it
        ModelFormatError = ValueError
    from fabric_jax.solvers.policy_io import PolicyFileError, read_policy, write_policy

    enable_compilation_cache()
    generated = args.path.startswith("generator:")
    path = Path(args.path)
    try:
        stem = generated_model(args.path).name if generated else path.stem
    except ValueError as e:
        print(f"fabric-solve: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(stem + ".policy")
    try:
        if not generated and not path.is_file():
            raise FileNotFoundError(f"{path}: no such model file")
        model, policy, seconds, compile_s, search = solve_file(
            path, time_limit=args.time_limit, belief_points=args.belief_points, max_iter=args.max_iter,
            precision=args.precision, alphas=args.alphas, seed=args.seed, memory_limit=args.memory_limit,
            max_belief_points=args.max_belief_points, clock=args.clock,
            options={k: v for k, v in (("expansion", args.expansion), ("n_trials", args.trials),
                                       ("trial_depth", args.trial_depth), ("trial_gap", args.trial_gap),
                                       ("sweeps", args.sweeps), ("upper_lookahead", args.upper_lookahead),
                                       ("upper_search", args.upper_search),
                                       ("upper_search_time", args.upper_search_time),
                                       ("upper_delay", args.upper_delay if args.upper_delay == "auto"
                                        else int(args.upper_delay))) if v is not None},
            log=lambda msg: print(f"fabric-solve: {msg}", file=sys.stderr, flush=True), return_search=True,
        )
    except MemoryLimitError as e:
        print(f"fabric-solve: error: {path}: {e}", file=sys.stderr)
        return 2
    except (ModelFormatError, ModelError, FileNotFoundError, IsADirectoryError, PermissionError, UnicodeDecodeError) as e:
        print(f"fabric-solve: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # XLA out of memory despite the plan: say so instead of a traceback
        if "RESOURCE_EXHAUSTED" not in str(e):
            raise
        print(f"fabric-solve: error: {path}: out of memory during the solve (the estimate was too low): "
              f"lower --belief-points or --memory-limit. XLA: {str(e).splitlines()[0][:300]}", file=sys.stderr)
        return 1
    except ValueError as e:  # e.g. unknown suffix, unsolvable model (gamma = 1)
        print(f"fabric-solve: error: {path}: {e}" if str(path) not in str(e) else f"fabric-solve: error: {e}",
              file=sys.stderr)
        return 2

    import numpy as np

    try:
        write_policy(policy, out, model_name=model.name if generated else path.name)
        back = read_policy(out, model=model)
    except (OSError, PolicyFileError) as e:
        print(f"fabric-solve: error: cannot write policy {out}: {e}", file=sys.stderr)
        return 1
    lower, upper = float(policy.lower), float(policy.upper)
    verified = bool(np.isclose(float(back.lower), lower, rtol=1e-5, atol=1e-5 * max(1.0, abs(lower))))
    record = {
        "model": args.path,
        "lower": _finite(lower),
        "upper": _finite(upper),
        "gap": _finite(upper - lower),
        "relative_gap": _finite((upper - lower) / abs(lower)) if lower != 0 else None,
        "n_alpha": int(np.asarray(back.valid).sum()),
        "iterations": int(policy.iterations),
        "converged": bool(policy.converged),
        "seconds": round(seconds, 4),
        "compile_seconds": None if compile_s is None else round(compile_s, 4),
        "out": str(out),
        "policy_verified": verified,
    }
    if search is not None:  # the solve's own upper bound and the search's, beside the reported min of both
        record["upper_search"] = {"start": _finite(search.start), "upper": _finite(search.upper),
                                  "tree_lower": _finite(search.lower), "nodes": search.nodes,
                                  "expansions": search.expansions, "max_depth": search.max_depth,
                                  "seconds": round(search.seconds, 2)}
    print(json.dumps(record, allow_nan=False), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
