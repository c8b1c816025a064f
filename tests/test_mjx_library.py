"""The library stage's candidates evaluated on the event backend calibrated from MJX
(``generate_library(evaluation="event_mjx")``, experiment=paper's choice, issue 19): an MJX rollout of
the named entries (base, reactive) against the evaluation humans fits the event backend's durations,
belt wait and placement rates (``mjx_calibrated_world``), and every candidate is evaluated in that world.

Tiny: 3 candidates + base + reactive, 2 humans, 2 tasks of at most 10 decisions on a short belt; one MJX
compile (the calibration rollout of 2 entries x 2 humans x 2 tasks side by side in one round, experiment=paper's
``library.calibration_one_round``; ``mjx_calibrated_world`` called again with the same shapes reuses it).
"""

import dataclasses

import jax
import numpy as np

from fabric_jax.abps.library import generate_library, mjx_calibrated_world
from fabric_jax.humans.model import sample_types
from fabric_jax.models.library import user_study_apomdp
from fabric_jax.sim.params import as_env_params
from fabric_jax.sim.rollout import Scenario
from fabric_jax.sim.scene import SceneConfig
from test_abps_library import cheap_solve

SCENE = SceneConfig(belt_start=-0.4, belt_end=0.3, wait_time=4.0)
SC = Scenario(max_steps=10, backend="mjx", scene=SCENE, log_poses=False)
N, K, M = 3, 4, 2


def _gen(evaluation, **kw):
    return generate_library(jax.random.key(4), user_study_apomdp(), n_candidates=N, n_eval_humans=M, eval_tasks=2,
                            prune_fraction=0.0, k=K, scenario=SC, solve_fn=cheap_solve, evaluation=evaluation,
                            return_info=True, **kw)


def test_event_evaluation_calibrated_from_mjx():
    lib, info = _gen("event_mjx", calibration_one_round=True)
    assert info["evaluation"] == "event_mjx" and info["backend"] == "event" and info["calibration_entries"] == 2
    assert info["calibration_steps"] > 0 and info["tasks"] == (N + 2) * M * 2
    assert lib.names[0] == "base" and lib.names[-1] == "reactive" and lib.n_policies == K
    assert np.isfinite(lib.report.mean_utility).all()

    # the same calibration by hand (generate_library's keys, humans and scenario): the MJX rollout of base and
    # reactive, then the event evaluation in the fitted world gives the same library
    _, _, k_hum, k_roll, _ = jax.random.split(jax.random.key(4), 5)
    humans = sample_types(k_hum, M).traits
    sc = dataclasses.replace(SC, n_tasks=2, log_steps=False)
    named = jax.tree_util.tree_map(lambda x: x[np.array([0, K - 1])], lib.robot_policies)
    world, cal = mjx_calibrated_world(jax.random.fold_in(k_roll, 1), named, humans, sc, one_round=True)
    assert cal["steps"] == info["calibration_steps"] and cal == dict(steps=cal["steps"], **info["calibration_mjx"])
    # the MJX rollout's depth: one round, the 2 tasks side by side: one task's <= 10 decisions of <= 32 ticks
    assert cal["rounds"] == 1 and 0 < cal["dependent_ticks"] <= 10 * 32
    # ... as wide as every task of the 2 x M pairs at once
    assert cal["executed_physics_steps"] == cal["dependent_ticks"] * 2 * M * 2 * SCENE.n_substeps
    assert cal["executed_physics_steps"] >= cal["useful_physics_steps"] > 0
    ev, ev_info = _gen("event", env_params=world)
    assert ev_info["evaluation"] == "event" and "calibration_steps" not in ev_info
    assert ev.names == lib.names
    np.testing.assert_array_equal(ev.report.mean_utility, lib.report.mean_utility)

    # the calibration changed the world's event model (durations fitted to the MJX steps), and with it the utilities
    plain = as_env_params(sc).event
    assert not np.allclose(np.asarray(world.event.log_median), np.asarray(plain.log_median))
    unc, _ = _gen("event")
    assert not np.allclose(unc.report.mean_utility, lib.report.mean_utility)
