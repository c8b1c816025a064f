"""Trial search (``PBVIConfig.expansion="trials"``): valid, monotone bounds; near-optimal on Tiger and
RockSample(3,2); the options checked and reachable from ``fabric-solve``."""

import functools
import json

import jax
import numpy as np
import pytest

from fabric_jax.models.generators import rock_sample
from fabric_jax.solvers import pbvi
from fabric_jax.solvers.pbvi import PBVIConfig, init, prepare, solve_pomdp, solver_inputs, step
from fabric_jax.solvers.simulate import simulate, truncation_bound
from test_pbvi import SARSOP_TIGER, tiger

RS32_VALUE = (15.0840, 15.0841)  # RockSample(3,2): lower / upper of a converged solve (128 beliefs, 14 iterations)

TRIALS = PBVIConfig(n_beliefs=32, expansion="trials", n_trials=2, trial_depth=20, sweeps=5, grid=0,
                    stall_iter=100)


@pytest.fixture(scope="module")
def rs32_run():
    """RockSample(3,2) (37 states), 12 trial iterations: the dense model and the bounds after each."""
    m = rock_sample(3, 2)
    cfg = TRIALS.replace(max_iter=12)
    inp = solver_inputs(m, cfg)
    tb = jax.jit(functools.partial(prepare, config=cfg))(inp)
    st = jax.jit(functools.partial(init, config=cfg))(tb, jax.random.PRNGKey(1))
    stepf = jax.jit(functools.partial(step, config=cfg))
    bounds = [(float(st.lower), float(st.upper))]
    for _ in range(cfg.max_iter):
        st = stepf(tb, st)
        bounds.append((float(st.lower), float(st.upper)))
    pol = jax.jit(functools.partial(pbvi.finish, config=cfg))(tb, st)
    return m, np.array(bounds), pol, st


def test_trials_bounds_are_ordered_and_monotone(rs32_run):
    _, b, _, st = rs32_run
    lo, up = b[:, 0], b[:, 1]
    assert np.all(lo <= up + 1e-4)
    assert np.all(np.diff(lo) >= -1e-4), lo  # a backup at b0 keeps the best vector there
    assert np.all(np.diff(up) <= 1e-4), up  # point values only fall
    assert lo[-1] > lo[0] + 1.0  # the trials found something
    assert RS32_VALUE[0] - 0.01 * RS32_VALUE[0] <= lo[-1] <= RS32_VALUE[1] + 1e-3  # near-optimal
    assert int(st.n_filled) > 1  # and their beliefs joined the set


def test_trials_lower_bound_is_the_simulated_value_at_most(rs32_run):
    m, b, pol, _ = rs32_run
    sim = simulate(jax.random.PRNGKey(3), m, pol, n_episodes=2000, horizon=120)
    slack = 3.0 * float(sim.std_err) + truncation_bound(m, 120)
    assert float(pol.lower) <= float(sim.mean_return) + slack
    assert float(sim.mean_return) <= float(pol.upper) + slack  # the upper bound bounds the policy too
    assert abs(float(pol.lower) - b[-1, 0]) < 1e-4


def test_trials_reach_tiger_optimum():
    p = solve_pomdp(tiger(), TRIALS.replace(max_iter=60, tol=1e-4))
    lo, up = float(p.lower), float(p.upper)
    assert abs(lo - SARSOP_TIGER[0]) <= 0.01 * SARSOP_TIGER[0]
    assert lo <= SARSOP_TIGER[1] + 1e-3 and up >= SARSOP_TIGER[0] - 1e-3 and up >= lo


def test_trial_options_are_checked_and_the_cli_runs_them(tmp_path, capsys):
    with pytest.raises(ValueError, match="expansion='deep'"):
        PBVIConfig(expansion="deep")
    with pytest.raises(ValueError, match="n_trials=0"):
        PBVIConfig(n_trials=0)
    from fabric_jax.solvers.cli import main

    assert main(["generator:rock_sample:n=2,k=1", "--trials", "0"]) == 2
    assert "--trials 0" in capsys.readouterr().err
    out = tmp_path / "rs21.policy"
    assert main(["generator:rock_sample:n=2,k=1", "--expansion", "trials", "--trials", "2", "--trial-depth", "10",
                 "--max-iter", "8", "--belief-points", "16", "--out", str(out)]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["policy_verified"] and rec["iterations"] <= 8 and rec["lower"] <= rec["upper"] + 1e-4


def test_upper_bound_at_the_likeliest_observations_is_the_sawtooth_or_looser_but_valid():
    """``upper_obs`` m < Z: the sawtooth at the m most likely observations of each (b, a), FIB at the others: the
    full sawtooth's value where those m are all the possible ones, between it and FIB elsewhere."""
    from fabric_jax.models.generators import random_sparse

    m = random_sparse(300, 2, 8, nnz_t=2, nnz_o=1, seed=3, sparse=True)
    cfg = PBVIConfig(n_beliefs=16, n_walkers=4, sweeps=2, max_iter=4, grid=0, anchor_support=None)
    inp = solver_inputs(m, cfg)
    tb = jax.jit(functools.partial(prepare, config=cfg))(inp)
    st = jax.jit(functools.partial(init, config=cfg))(tb, jax.random.PRNGKey(0))
    stepf = jax.jit(functools.partial(step, config=cfg))
    for _ in range(4):
        st = stepf(tb, st)

    def u(c):
        an = pbvi._anchors(tb, st.beliefs, st.belief_valid, st.upper_points, st.upper_corners, c)
        return pbvi._upper_succ(tb, st.beliefs, an, an.ub, an.coef, c)

    full, part = (np.asarray(jax.jit(lambda: u(cfg.replace(upper_obs=k)))()) for k in (8, 2))
    tau = np.asarray(pbvi._pred(tb.inp, st.beliefs))[:, :, None, :] * np.asarray(tb.Oz)[None]
    fib = np.max(tau @ np.asarray(tb.Qf).T, axis=-1)
    covered = np.sum(np.sum(tau, -1) > 0, -1) <= 2  # (N, A): at most 2 possible observations
    v = np.asarray(st.belief_valid)
    assert np.all(part >= full - 1e-4) and np.all(part <= fib + 1e-4) and np.all(full <= fib + 1e-4)
    np.testing.assert_allclose(part[v][covered[v]], full[v][covered[v]], rtol=1e-5, atol=1e-5)
    assert covered[v].any() and (~covered[v]).any() and np.any(part[v][~covered[v]] > full[v][~covered[v]] + 1e-4)


def test_cli_expansion_auto_uses_trials_from_256_states_and_says_so(tmp_path, capsys):
    """``fabric-solve --expansion auto`` (the default): the trial search for models of >= 256 states (where it beat
    the walkers and SARSOP's 100 s bound), the walkers below, and the choice in the log."""
    from fabric_jax.solvers.cli import AUTO_TRIALS_STATES, auto_expansion, main

    assert (auto_expansion(AUTO_TRIALS_STATES - 1), auto_expansion(AUTO_TRIALS_STATES)) == ("walkers", "trials")
    assert auto_expansion(3328) == "trials" and auto_expansion(12) == "walkers"
    assert main(["generator:rock_sample:n=2,k=1", "--max-iter", "4", "--belief-points", "16",
                 "--out", str(tmp_path / "rs21.policy")]) == 0
    assert "expansion: walkers (auto," in capsys.readouterr().err
