"""Batched point-based solve of N perturbed base A-POMDPs in one call, and the same single model with pomdp_py.

    python benchmarks/bench_solve.py [--n 1 64 1024] [--belief-points 64] [--max-iter 300] [--grid auto|0|M]
                                     [--pomdppy /work/venv-pomdppy/bin/python] [--out result.json]

Per N: ``perturb_batch`` (concentration 50) of the user-study A-POMDP, then the
jitted vmapped solve that ``solve_pomdp_batch`` runs: compiled ahead of time
("compile s"), then run once ("solve s"); "validate s" is the per-model check
``solve_pomdp_batch`` does before solving.
Memory: the device's peak bytes in use where the backend reports them (GPU),
else the process' peak RSS (CPU; ``ru_maxrss``, so it includes everything the
process did before). Gaps: upper - lower at b0, relative to |upper|, over the batch;
``--grid 0`` turns the Freudenthal-grid upper bound off (the sawtooth and FIB alone, as before it).

pomdp_py (https://github.com/h2r/pomdp-py) has no point-based solver; its exact
``ValueIteration`` is exponential in the horizon, so the comparison is its online
POUCT planner (histogram belief, exact Bayes update) on the base model: for a
growing number of simulations per decision, the mean discounted return of
episodes (``--episodes`` x ``--horizon`` steps, same seeds for every budget) and
the planning time per episode. "Equal value" is the smallest budget whose return
reaches our policy's simulated return (same horizon) minus two standard errors;
the ratio is pomdp_py's planning time per episode at that budget over our solve
time for one model (plus our per-episode decision time, negligible). pomdp_py runs
in a separate interpreter (``--pomdppy``; it needs only numpy and pomdp_py); if that
interpreter or the package is missing, that part is skipped and the JSON says why.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# --------------------------------------------------------------------------- pomdp_py worker (no jax here)


def _pomdppy_worker(npz_path: str, budgets: list[int], episodes: int, horizon: int, max_depth: int, seed: int):
    """Runs inside the pomdp_py interpreter: POUCT on the tabular model in ``npz_path``; prints one JSON line."""
    import pomdp_py

    d = np.load(npz_path)
    T, O, R, gamma, b0 = d["T"], d["O"], d["R"], float(d["gamma"]), d["b0"]
    A, S, _ = T.shape
    Z = O.shape[-1]

    class St(pomdp_py.State):
        def __init__(self, i):
            self.i = int(i)

        def __hash__(self):
            return self.i

        def __eq__(self, o):
            return isinstance(o, St) and o.i == self.i

    class Ac(pomdp_py.Action):
        def __init__(self, i):
            self.i = int(i)

        def __hash__(self):
            return self.i

        def __eq__(self, o):
            return isinstance(o, Ac) and o.i == self.i

    class Ob(pomdp_py.Observation):
        def __init__(self, i):
            self.i = int(i)

        def __hash__(self):
            return self.i

        def __eq__(self, o):
            return isinstance(o, Ob) and o.i == self.i

    states, actions, obs = [St(i) for i in range(S)], [Ac(i) for i in range(A)], [Ob(i) for i in range(Z)]
    rng = np.random.default_rng(seed)
    cT, cO = np.cumsum(T, axis=-1), np.cumsum(O, axis=-1)

    def draw(cdf):
        return min(int(np.searchsorted(cdf, rng.random(), side="right")), len(cdf) - 1)

    class TM(pomdp_py.TransitionModel):
        def probability(self, ns, s, a):
            return float(T[a.i, s.i, ns.i])

        def sample(self, s, a):
            return states[draw(cT[a.i, s.i])]

        def get_all_states(self):
            return states

    class OM(pomdp_py.ObservationModel):
        def probability(self, o, ns, a):
            return float(O[a.i, ns.i, o.i])

        def sample(self, ns, a):
            return obs[draw(cO[a.i, ns.i])]

        def get_all_observations(self):
            return obs

    class RM(pomdp_py.RewardModel):
        def sample(self, s, a, ns):
            return float(R[a.i, s.i, ns.i])

    class PM(pomdp_py.RolloutPolicy):
        def sample(self, s):
            return actions[int(rng.integers(A))]

        def rollout(self, s, h=None):
            return self.sample(s)

        def get_all_actions(self, state=None, history=None):
            return actions

    def belief0():
        return pomdp_py.Histogram({states[i]: float(b0[i]) for i in range(S)})

    rows = []
    for n_sims in budgets:
        rets, plan_s = [], 0.0
        ep_rng = np.random.default_rng(seed + 1)
        for e in range(episodes):
            s = states[int(ep_rng.choice(S, p=b0))]
            agent = pomdp_py.Agent(belief0(), PM(), TM(), OM(), RM())
            planner = pomdp_py.POUCT(max_depth=max_depth, discount_factor=gamma, num_sims=n_sims,
                                     exploration_const=float(np.max(np.abs(R))) / (1 - gamma) * 0.1,
                                     rollout_policy=agent.policy_model)
            ret, disc = 0.0, 1.0
            for _ in range(horizon):
                t0 = time.perf_counter()
                a = planner.plan(agent)
                plan_s += time.perf_counter() - t0
                ns = int(ep_rng.choice(S, p=T[a.i, s.i]))
                z = int(ep_rng.choice(Z, p=O[a.i, ns]))
                ret += disc * float(R[a.i, s.i, ns])
                disc *= gamma
                t0 = time.perf_counter()
                nb = pomdp_py.update_histogram_belief(agent.cur_belief, a, obs[z], agent.observation_model,
                                                      agent.transition_model)
                agent.set_belief(nb)
                planner.update(agent, a, obs[z])
                plan_s += time.perf_counter() - t0
                s = states[ns]
            rets.append(ret)
        rets = np.asarray(rets)
        rows.append({"num_sims": n_sims, "mean_return": float(rets.mean()),
                     "std_err": float(rets.std(ddof=1) / np.sqrt(len(rets))),
                     "plan_s_per_episode": plan_s / episodes, "plan_ms_per_decision": 1e3 * plan_s / (episodes * horizon)})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    from importlib.metadata import version

    print(json.dumps({"pomdp_py_version": version("pomdp-py"), "rows": rows}))


# --------------------------------------------------------------------------- the jax side


def _peak_memory(jax):
    dev = jax.devices()[0]
    try:
        stats = dev.memory_stats() or {}
    except Exception:  # noqa: BLE001 - backends without memory stats
        stats = {}
    if "peak_bytes_in_use" in stats:
        return {"kind": "device peak_bytes_in_use", "bytes": int(stats["peak_bytes_in_use"])}
    return {"kind": "process peak RSS (ru_maxrss)", "bytes": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024}


def _gap_stats(pol):
    lo, up = np.asarray(pol.lower, np.float64), np.asarray(pol.upper, np.float64)
    rel = (up - lo) / np.maximum(np.abs(up), 1e-12)
    it = np.asarray(pol.iterations)
    return {"lower_mean": float(lo.mean()), "upper_mean": float(up.mean()),
            "rel_gap_median": float(np.median(rel)), "rel_gap_max": float(rel.max()),
            "frac_within_1pct": float(np.mean(rel <= 0.01)), "converged_frac": float(np.mean(np.asarray(pol.converged))),
            "iterations_median": float(np.median(it)), "iterations_max": int(it.max())}


def bench_batch(jax, base, n, cfg, seed):
    """Compile (AOT, timed apart) and run once the batched solve of n perturbed models."""
    from fabric_jax.models.perturb import perturb_batch
    from fabric_jax.solvers.pbvi import batch_solver, check_batch, plan_inputs, solver_inputs

    k_models, k_solve = jax.random.split(jax.random.PRNGKey(seed))
    models = jax.block_until_ready(perturb_batch(k_models, base, n))
    keys = jax.random.split(k_solve, n)
    inp = solver_inputs(models, cfg)
    plan = plan_inputs(cfg, inp, n)
    t0 = time.perf_counter()
    compiled = batch_solver(plan.config).lower(inp, keys).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    pol = jax.block_until_ready(compiled(inp, keys))
    solve_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    check_batch(models)  # the validation solve_pomdp_batch does before solving
    check_s = time.perf_counter() - t0
    return {"n": n, "compile_s": compile_s, "solve_s": solve_s, "validate_s": check_s,
            "models_per_s": n / solve_s, **_gap_stats(pol), "memory": _peak_memory(jax)}


def bench_pomdppy(jax, base, cfg, args):
    from fabric_jax.solvers.pbvi import solve_pomdp
    from fabric_jax.solvers.simulate import simulate

    py = args.pomdppy
    if not py or not Path(py).exists():
        return {"skipped": f"no pomdp_py interpreter at {py!r}"}
    chk = subprocess.run([py, "-c", "import pomdp_py, numpy"], capture_output=True, text=True)
    if chk.returncode != 0:
        return {"skipped": f"{py}: pomdp_py not importable: {chk.stderr.strip()[-300:]}"}
    jax.block_until_ready(solve_pomdp(base, cfg))  # compile
    t0 = time.perf_counter()
    pol = jax.block_until_ready(solve_pomdp(base, cfg))
    ours_s = time.perf_counter() - t0
    sim = simulate(jax.random.PRNGKey(args.seed), base, pol, n_episodes=1000, horizon=args.horizon)
    ours_ret, ours_se = float(sim.mean_return), float(sim.std_err)
    with tempfile.TemporaryDirectory() as td:
        npz = Path(td) / "model.npz"
        np.savez(npz, **{k: np.asarray(getattr(base, k), np.float64) for k in ("T", "O", "R", "gamma", "b0")})
        cmd = [py, str(Path(__file__).resolve()), "--pomdppy-worker", str(npz), "--episodes", str(args.episodes),
               "--horizon", str(args.horizon), "--budgets", *map(str, args.budgets), "--seed", str(args.seed),
               "--max-depth", str(args.max_depth)]
        t0 = time.perf_counter()
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=args.pomdppy_timeout)
        wall = time.perf_counter() - t0
    if out.returncode != 0:
        return {"skipped": f"pomdp_py worker failed: {out.stderr.strip()[-500:]}"}
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res.update({"worker_wall_s": wall, "ours_solve_s": ours_s, "ours_lower": float(pol.lower),
                "ours_upper": float(pol.upper), "ours_sim_return": ours_ret, "ours_sim_std_err": ours_se,
                "episodes": args.episodes, "horizon": args.horizon})
    equal = [r for r in res["rows"] if r["mean_return"] >= ours_ret - 2 * max(ours_se, r["std_err"])]
    if equal:
        r = equal[0]
        res["equal_value_budget"] = r["num_sims"]
        res["time_ratio_pomdppy_over_ours"] = r["plan_s_per_episode"] / ours_s
    else:
        res["equal_value_budget"] = None
        res["time_ratio_pomdppy_over_ours"] = None
        res["note"] = ("no POUCT budget reached our policy's return; ratio >= "
                       f"{res['rows'][-1]['plan_s_per_episode'] / ours_s:.3g}" if res["rows"] else "no rows")
    return res


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, nargs="+", default=[1, 64, 1024])
    p.add_argument("--belief-points", type=int, default=64)
    p.add_argument("--max-iter", type=int, default=300)
    p.add_argument("--tol", type=float, default=0.01, help="relative gap target at b0 (default 1 %%)")
    p.add_argument("--chunk", type=int, default=64, help="beliefs per backup chunk (lower: less memory)")
    p.add_argument("--sweeps", type=int, default=30, help="policy-graph sweeps per iteration")
    p.add_argument("--grid", default="auto",
                   help="Freudenthal-grid upper bound: resolution M >= 2, 0 off, 'auto' (default; M = 4 here)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pomdppy", default="/work/venv-pomdppy/bin/python",
                   help="python interpreter with pomdp_py installed ('' to skip)")
    p.add_argument("--budgets", type=int, nargs="+", default=[10, 30, 100, 300])
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--horizon", type=int, default=50)
    p.add_argument("--max-depth", type=int, default=20, help="POUCT tree depth")
    p.add_argument("--pomdppy-timeout", type=float, default=1800)
    p.add_argument("--out", default=None)
    p.add_argument("--pomdppy-worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.pomdppy_worker:
        _pomdppy_worker(args.pomdppy_worker, args.budgets, args.episodes, args.horizon, args.max_depth, args.seed)
        return

    import jax

    from fabric_jax.models.library import user_study_apomdp
    from fabric_jax.solvers.pbvi import PBVIConfig

    base = user_study_apomdp()
    cfg = PBVIConfig(n_beliefs=args.belief_points, max_iter=args.max_iter, tol=args.tol, chunk=args.chunk,
                     sweeps=args.sweeps, grid=args.grid if args.grid == "auto" else int(args.grid))
    dev = jax.devices()[0]
    result = {
        "benchmark": "bench_solve", "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "device": {"platform": dev.platform, "kind": dev.device_kind, "count": jax.device_count(),
                   "host": platform.processor() or platform.machine(), "cpu_count": os.cpu_count()},
        "jax": jax.__version__, "model": "user_study_apomdp", "shape": list(np.shape(base.O)),
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}, "batches": [],
    }
    print(f"device {dev.platform}/{dev.device_kind}; model user_study_apomdp S={base.n_states} A={base.n_actions} "
          f"Z={base.n_obs}; PBVIConfig(n_beliefs={cfg.n_beliefs}, max_iter={cfg.max_iter}, tol={cfg.tol}, "
          f"grid={cfg.grid} -> M={cfg.resolved(base.n_states).grid})", flush=True)
    print("| N | compile s | solve s | validate s | models/s | lower (mean) | upper (mean) | "
          "rel. gap median / max | within 1 % | iterations median / max | peak memory |", flush=True)
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |", flush=True)
    for n in args.n:
        row = bench_batch(jax, base, n, cfg, args.seed)
        result["batches"].append(row)
        print(f"| {n} | {row['compile_s']:.2f} | {row['solve_s']:.2f} | {row['validate_s']:.2f} | {row['models_per_s']:.2f} | "
              f"{row['lower_mean']:.2f} | {row['upper_mean']:.2f} | {row['rel_gap_median']:.2%} / "
              f"{row['rel_gap_max']:.2%} | {row['frac_within_1pct']:.0%} | {row['iterations_median']:.0f} / "
              f"{row['iterations_max']} | {row['memory']['bytes'] / 2**20:.0f} MiB ({row['memory']['kind']}) |",
              flush=True)
    if args.pomdppy:
        res = bench_pomdppy(jax, base, cfg, args)
        result["pomdp_py"] = res
        if "skipped" in res:
            print(f"\npomdp_py: skipped ({res['skipped']})")
        else:
            print(f"\npomdp_py {res['pomdp_py_version']} POUCT (depth {args.max_depth}, {args.episodes} episodes x "
                  f"{args.horizon} steps) vs our single solve {res['ours_solve_s']:.2f} s, simulated return "
                  f"{res['ours_sim_return']:.2f} +- {res['ours_sim_std_err']:.2f} (bounds {res['ours_lower']:.2f} / "
                  f"{res['ours_upper']:.2f})")
            print("| sims/decision | return | ms/decision | planning s/episode |")
            print("| --- | --- | --- | --- |")
            for r in res["rows"]:
                print(f"| {r['num_sims']} | {r['mean_return']:.2f} +- {r['std_err']:.2f} | "
                      f"{r['plan_ms_per_decision']:.1f} | {r['plan_s_per_episode']:.2f} |")
            print(f"equal value at {res['equal_value_budget']} sims; time ratio pomdp_py / ours: "
                  f"{res['time_ratio_pomdppy_over_ours']}" + (f" ({res['note']})" if res.get("note") else ""))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
