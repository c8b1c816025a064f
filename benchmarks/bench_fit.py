"""Fitting-time benchmark: supervised counts, gradient ML (optax Adam) and EM on N logged sequences.

    python benchmarks/bench_fit.py [--n 10000] [--length 30] [--steps 100] [--em-iterations 20]
                                   [--model user_study] [--out results.json]

Data: ``--n`` labelled sequences of ``--length`` steps sampled from the built-in A-POMDP
(uniform random actions); every fit starts from a perturbed copy of it (same zero
structure). Timed per method: each of ``--repeat`` calls (compile + run: the fitters jit
their loop per call), results pulled to numpy. Also reported: the log-likelihood per step before/after and the largest
|T - T_true|, |O - O_true| of the fit. Runs unchanged on CPU and GPU (jax picks the device).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000, help="number of sequences")
    ap.add_argument("--length", type=int, default=30, help="steps per sequence")
    ap.add_argument("--steps", type=int, default=100, help="gradient (Adam) steps")
    ap.add_argument("--em-iterations", type=int, default=20)
    ap.add_argument("--model", default="user_study")
    ap.add_argument("--methods", default="supervised,gradient,em")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=2, help="calls per method (the fitters build their jitted "
                    "loop per call, so every call includes its compile; the minimum is reported too)")
    ap.add_argument("--out", default=None, help="write the JSON result here")
    a = ap.parse_args(argv)

    import jax
    import numpy as np

    from fabric_jax.learning.supervised import fit_supervised
    from fabric_jax.learning.synthetic import sample_sequences
    from fabric_jax.learning.unsupervised import fit_em, fit_gradient, sequence_loglik
    from fabric_jax.models.library import base_apomdp
    from fabric_jax.models.perturb import perturb

    truth = base_apomdp(a.model)
    start = _perturbed(perturb, truth, jax.random.key(a.seed + 1))
    t0 = time.perf_counter()
    seqs = sample_sequences(jax.random.key(a.seed), truth, a.n, a.length)
    t_sample = time.perf_counter() - t0
    n_steps = seqs.n_steps

    def ll(model):
        return float(np.asarray(sequence_loglik(model, seqs)).sum()) / n_steps

    runs = {
        "supervised": lambda: fit_supervised(start, seqs, strength=10.0).model,
        "gradient": lambda: fit_gradient(start, seqs, steps=a.steps, learning_rate=0.05).model,
        "em": lambda: fit_em(start, seqs, iterations=a.em_iterations).model,
    }
    results = {}
    ll0 = ll(start)
    for name in a.methods.split(","):
        times = []
        for _ in range(max(1, a.repeat)):
            t0 = time.perf_counter()
            model = runs[name]()
            times.append(time.perf_counter() - t0)
        first, second = times[0], min(times)
        results[name] = {
            "first_call_s": round(first, 3), "min_call_s": round(second, 3), "calls": len(times),
            "loglik_per_step_before": round(ll0, 5), "loglik_per_step_after": round(ll(model), 5),
            "max_err_T": round(float(np.abs(np.asarray(model.T) - np.asarray(truth.T)).max()), 4),
            "max_err_O": round(float(np.abs(np.asarray(model.O) - np.asarray(truth.O)).max()), 4),
            **({"steps": a.steps} if name == "gradient" else {}),
            **({"iterations": a.em_iterations} if name == "em" else {}),
        }
        print(f"{name:10s} first {first:8.3f} s  min {second:8.3f} s  "
              f"ll/step {ll0:.4f} -> {results[name]['loglik_per_step_after']:.4f}", flush=True)
    dev = jax.devices()[0]
    out = {
        "benchmark": "fit", "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:])),
        "device": {"platform": dev.platform, "kind": dev.device_kind, "count": jax.device_count()},
        "host": {"cpus": os.cpu_count(), "machine": platform.machine(),
                 "loadavg": os.getloadavg() if hasattr(os, "getloadavg") else None},
        "jax": jax.__version__, "model": a.model, "n_sequences": a.n, "length": a.length, "n_steps": n_steps,
        "sample_s": round(t_sample, 3), "results": results,
    }
    print(json.dumps(out, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    return out


def _perturbed(perturb, truth, key):
    """One perturbation of ``truth`` (same zero structure, Dirichlet concentration 20) as the starting model."""
    import numpy as np

    m = perturb(key, truth, concentration=20.0).as_numpy()
    T = np.asarray(m.T, np.float64)
    O = np.asarray(m.O, np.float64)
    return m.replace(T=T / T.sum(-1, keepdims=True), O=O / O.sum(-1, keepdims=True), name="start")


if __name__ == "__main__":
    main()
