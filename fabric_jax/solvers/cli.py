"""``fabric-solve``: solve a ``.pomdp``/``.pomdpx`` model file and write a SARSOP ``.policy`` file.

Usage (like APPL's ``pomdpsol``)::

    fabric-solve PATH [--time-limit S] [--belief-points N] [--out POLICY]
                      [--max-iter N] [--precision P] [--alphas K] [--seed N]

Prints exactly one JSON line on stdout::

    {"model": ..., "lower": ..., "upper": ..., "gap": ..., "n_alpha": ..., "iterations": ...,
     "converged": ..., "seconds": ..., "compile_seconds": ..., "out": ..., "policy_verified": ...}

``lower``/``upper`` bound the optimal value at the model's ``b0``; ``seconds`` is
the wall time of the solve (compilation included; ``compile_seconds`` is its
compilation part under ``--time-limit``, null otherwise); ``policy_verified`` says the
written file was read back and gives the same value at ``b0``. The default output
is ``<model stem>.policy`` in the current directory.

Time limit: the solver iterates in chunks (one compile) and stops when the time
is spent (counted after compilation, at least one iteration), when the gap at ``b0`` is
within ``--precision``, when the bounds stall, or after ``--max-iter`` iterations;
the JSON line says which through ``converged`` and ``iterations``.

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

__all__ = ["main", "solve_file"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fabric-solve",
        description="Solve a POMDP model file (.pomdp Cassandra or .pomdpx APPL) and write a SARSOP .policy file.",
    )
    from fabric_jax import __version__

    p.add_argument("--version", action="version", version=f"fabric-solve (fabric_jax) {__version__}")
    p.add_argument("path", metavar="PATH", help="model file (.pomdp or .pomdpx)")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="wall-clock limit for the solve, seconds (default: none, run --max-iter iterations)")
    p.add_argument("--belief-points", type=int, default=256, metavar="N", help="belief-set capacity (default 256)")
    p.add_argument("--out", default=None, metavar="POLICY", help="output policy file (default: <model stem>.policy)")
    p.add_argument("--max-iter", type=int, default=300, metavar="N", help="iteration cap (default 300)")
    p.add_argument("--precision", type=float, default=1e-3, metavar="P",
                   help="stop when upper - lower <= P * max(|lower|, |upper|) at b0 (default 1e-3)")
    p.add_argument("--alphas", type=int, default=None, metavar="K", help="cap on alpha vectors kept (default: all)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of belief expansion (default 0)")
    return p


def _finite(x: float):
    x = float(x)
    return x if math.isfinite(x) else None


def solve_file(path, *, time_limit=None, belief_points=256, max_iter=300, precision=1e-3, alphas=None, seed=0):
    """Load ``path`` and solve it. Returns ``(model, policy, seconds, compile seconds or None)``;
    under ``time_limit`` compilation is timed apart and not counted against the limit."""
    import jax

    from fabric_jax.models.io import load_model
    from fabric_jax.solvers.pbvi import PBVIConfig, solve_pomdp

    from fabric_jax.models.pomdp import POMDP

    model = load_model(path)
    if not isinstance(model, POMDP):
        raise ValueError(f"{path}: the file defines an {type(model).__name__} (no observations); "
                         "fabric-solve solves POMDPs")
    key = jax.random.PRNGKey(seed)
    base = dict(n_beliefs=belief_points, n_alphas=alphas, max_iter=max_iter, tol=precision)
    cfg = PBVIConfig(**base)
    t0 = time.perf_counter()
    if time_limit is None:
        policy = jax.block_until_ready(solve_pomdp(model, cfg, key))
        compile_s = None
    else:
        from fabric_jax.solvers.pbvi import check_solvable, solve_anytime, solver_inputs

        check_solvable(model)
        policy, info = solve_anytime(solver_inputs(model, cfg), cfg, key, float(time_limit))
        policy = jax.block_until_ready(policy).replace(action_names=tuple(model.actions))
        compile_s = info.compile_s
    return model, policy, time.perf_counter() - t0, compile_s


def main(argv=None) -> int:
    """Entry point of ``fabric-solve``; returns the exit code."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as e:  # argparse: usage error (2, message on stderr) or --help (0)
        return int(e.code or 0)
    errors = []
    if args.time_limit is not None and not (args.time_limit > 0 and math.isfinite(args.time_limit)):
        errors.append(f"--time-limit {args.time_limit} (expected a positive number of seconds)")
    if args.belief_points < 1:
        errors.append(f"--belief-points {args.belief_points} (expected >= 1)")
    if args.max_iter < 0:
        errors.append(f"--max-iter {args.max_iter} (expected >= 0)")
    if not args.precision >= 0:
        errors.append(f"--precision {args.precision} (expected >= 0)")
    if args.alphas is not None and args.alphas < 1:
        errors.append(f"--alphas {args.alphas} (expected >= 1)")
    if errors:
        for e in errors:
            print(f"fabric-solve: error: {e}", file=sys.stderr)
        return 2

    from fabric_jax.models.pomdp import ModelError

    try:
        from fabric_jax.models.io import ModelFormatError
    except ImportError:  # pragma: no cover - io always defines it
        ModelFormatError = ValueError
    from fabric_jax.solvers.policy_io import PolicyFileError, read_policy, write_policy

    path = Path(args.path)
    out = Path(args.out) if args.out else Path(path.stem + ".policy")
    try:
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such model file")
        model, policy, seconds, compile_s = solve_file(
            path, time_limit=args.time_limit, belief_points=args.belief_points, max_iter=args.max_iter,
            precision=args.precision, alphas=args.alphas, seed=args.seed,
        )
    except (ModelFormatError, ModelError, FileNotFoundError, IsADirectoryError, PermissionError, UnicodeDecodeError) as e:
        print(f"fabric-solve: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # e.g. unknown suffix, unsolvable model (gamma = 1)
        print(f"fabric-solve: error: {path}: {e}" if str(path) not in str(e) else f"fabric-solve: error: {e}",
              file=sys.stderr)
        return 2

    import numpy as np

    try:
        write_policy(policy, out, model_name=path.name)
        back = read_policy(out, model=model)
    except (OSError, PolicyFileError) as e:
        print(f"fabric-solve: error: cannot write policy {out}: {e}", file=sys.stderr)
        return 1
    lower, upper = float(policy.lower), float(policy.upper)
    verified = bool(np.isclose(float(back.lower), lower, rtol=1e-5, atol=1e-5 * max(1.0, abs(lower))))
    record = {
        "model": str(path),
        "lower": _finite(lower),
        "upper": _finite(upper),
        "gap": _finite(upper - lower),
        "n_alpha": int(np.asarray(back.valid).sum()),
        "iterations": int(policy.iterations),
        "converged": bool(policy.converged),
        "seconds": round(seconds, 4),
        "compile_seconds": None if compile_s is None else round(compile_s, 4),
        "out": str(out),
        "policy_verified": verified,
    }
    print(json.dumps(record, allow_nan=False), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
