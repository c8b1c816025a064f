"""Issue 14: with ABPS models trained in the (calibrated) simulation study, EI's mean regret is below random
selection's and below the best fixed policy's, on a small seeded grid.

The grid: four published policies (base, policy2, policy9, reactive; cheap alpha sets, no PBVI compile) against
four published types; the models are trained by rollouts in the simulation study's world (the package's shipped
calibration when there is one, else the defaults), then every method runs sessions of known types switching every
few tasks. Regret is the model-based one (best mean utility for the true type minus the chosen policy's), the
quantity ABPS optimises, averaged over seeds and tasks: 30 seeds, since EI and the best fixed policy are close on
this grid (EI - fixed -0.014, SE 0.013 for the study's logged-action humans and calibration, -0.025, SE 0.037 for
the belief humans), and 6 seeds (the test until 2026-12-20) leave an SE of about 0.13 on that difference.
"""

import dataclasses

import jax
import numpy as np
import pytest

from fabric_jax import fidelity
from fabric_jax.abps.evaluate import EvalScenario, evaluate
from fabric_jax.abps.library import library_from_files
from fabric_jax.abps.observation_model import fit_observation_model
from fabric_jax.abps.training import fit_grid
from fabric_jax.sim import study as st
from fabric_jax.sim.rollout import rollout
from fabric_jax.struct import take
from test_abps_library import cheap_solve

POLICIES = ("base", "policy2", "policy9", "reactive")
TYPES = ("distracted_noncollaborative", "expert_nontired_collaborative", "beginner_nontired_noncollaborative",
         "beginner_tired_collaborative")


@pytest.fixture(scope="module")
def regret():
    pol, typ = st.simulation_files()
    pol = [p for p in pol if p.stem in POLICIES]
    typ = [t for t in typ if t.stem in TYPES]
    lib = library_from_files(pol, solve_fn=cheap_solve, **st.SIM_REACTIVE)  # the study's reactive robot
    sc = st.simulation_scenario(n_tasks=1, max_steps=24)
    every, all_names = st.simulation_types(sc.human_config)  # the study's humans (on the logged actions' fit half)
    idx = np.array([list(all_names).index(t.stem) for t in typ])
    humans, names = take(every, idx), [all_names[i] for i in idx]
    env = st.setting_env_params("simulation_study", sc, calibrated=False)
    if fidelity.has_calibration():
        env = fidelity.calibrated_env_params(env, setting="simulation_study")
    # training rollouts in that world: every (policy, type) pair, 40 packages each
    train = dataclasses.replace(sc, n_tasks=40, obs_model=lib.obs_model, log_steps=True)
    steps, tasks, _ = rollout(jax.random.PRNGKey(0), lib.robot_policies, humans, train, env_params=env)
    P, T = lib.n_policies, len(names)
    obs = fit_observation_model(np.asarray(steps.code6).reshape(P, T, -1), np.asarray(steps.valid).reshape(P, T, -1))
    perf, obs, _ = fit_grid(lib, T, names, tasks, obs, train.n_tasks)
    cfg = EvalScenario(kind="known", n_tasks=12, switch_every=4, oracle="model", oracle_reps=1)
    ev = evaluate(jax.random.PRNGKey(1), lib, perf, obs, humans, names, cfg, ("ei", "random", "fixed", "oracle"),
                  30, sc, env)
    return ev.groupby("method").regret_model.mean(), perf


def test_the_grid_has_a_policy_choice_to_make(regret):
    """Not every type has the same best policy (else the best fixed policy is the oracle and EI cannot win)."""
    _, perf = regret
    assert len(set(np.asarray(perf.mu).argmax(1).tolist())) >= 2


def test_ei_regret_below_random_and_best_fixed(regret):
    r, _ = regret
    assert r["oracle"] == pytest.approx(0.0, abs=1e-5)  # float32 means
    assert r["ei"] < r["random"], f"EI {r['ei']:.3f} vs random {r['random']:.3f}"
    assert r["ei"] < r["fixed"], f"EI {r['ei']:.3f} vs best fixed {r['fixed']:.3f}"
