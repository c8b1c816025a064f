"""The original simulator's reactive robot (controllers.OBSERVATION_AGENT): its observation-to-state map, step by
step, and the option's plumbing (library, store, config)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.sim import controllers as ctl
from tests.cheap_policy import controller_library

# observables (detected, looking around, grasp attempt, warning, idle)
IDLE_SEEN = (True, False, False, False, True)
GRASP_SEEN = (True, False, True, False, False)
WARN_SEEN = (True, False, False, True, False)
AWAY = (False, False, False, False, False)


@pytest.fixture(scope="module")
def agent():
    lib = controller_library()
    reactive = jax.tree_util.tree_map(lambda x: x[1], lib)  # controller_library: APOMDP, REACTIVE, NONE
    assert int(reactive.kind) == ctl.REACTIVE
    return reactive.replace(reactive_rules=jnp.int32(ctl.OBSERVATION_AGENT), reactive_time_limit=jnp.float32(15.0))


def run(rp, steps):
    """Actions chosen before each step, the steps given as (observables, seconds, placed)."""
    rs = ctl.robot_reset(rp)
    acts, last = [], (True, False, False, False, False)  # the rollout's start: detected, no warning
    for obs5, dur, placed in steps:
        a = int(ctl.robot_act(rp, rs, jnp.bool_(last[3]), jnp.bool_(last[0])))
        acts.append(a)
        rs = ctl.robot_observe(rp, rs, jnp.int32(a), jnp.int32(0), jnp.float32(dur), jnp.bool_(placed),
                               jnp.bool_(False), obs5=jnp.asarray(obs5))
        last = obs5
    acts.append(int(ctl.robot_act(rp, rs, jnp.bool_(last[3]), jnp.bool_(last[0]))))
    return [("idle", "grasp", "cancel")[a] for a in acts]


def test_the_agent_takes_over_after_a_grasp_attempt_that_stored_nothing(agent):
    # a grasp attempt maps to TaskHuman (idle); the next observation without a placement -> HumanNeedsHelp
    assert run(agent, [(IDLE_SEEN, 2.0, False), (GRASP_SEEN, 2.0, False), (IDLE_SEEN, 2.0, False)]) == \
        ["idle", "idle", "idle", "grasp"]


def test_the_agent_forgets_an_attempt_that_placed_the_cube(agent):
    assert run(agent, [(GRASP_SEEN, 2.0, True), (IDLE_SEEN, 2.0, False)]) == ["idle", "idle", "idle"]


def test_the_agent_keeps_helping_until_the_human_grasps_or_warns(agent):
    seq = [(AWAY, 1.0, False), (IDLE_SEEN, 1.0, False), (IDLE_SEEN, 1.0, False), (WARN_SEEN, 1.0, False),
           (IDLE_SEEN, 1.0, False)]
    # away -> HumanNeedsHelp, kept through idle steps; a warning -> WarningReceived (cancel), kept while idle
    assert run(agent, seq) == ["idle", "grasp", "grasp", "grasp", "cancel", "cancel"]


def test_the_agent_times_out_at_its_limit_without_a_placement(agent):
    # the triggers would take over at once on a human not detected; the agent's idle human in view waits 15 s
    assert run(agent, [(IDLE_SEEN, 7.0, False), (IDLE_SEEN, 7.0, False), (IDLE_SEEN, 1.5, False)]) == \
        ["idle", "idle", "idle", "grasp"]


def test_the_triggers_read_afresh_each_step_and_stay_the_default():
    lib = controller_library()
    trig = jax.tree_util.tree_map(lambda x: x[1], lib)
    assert int(trig.reactive_rules) == ctl.TRIGGERS
    # a human away takes the triggers' robot over, a human back in view lets it idle again (no memory)
    assert run(trig, [(AWAY, 1.0, False), (IDLE_SEEN, 1.0, False)]) == ["idle", "grasp", "idle"]


def test_unknown_reactive_rules_are_refused_by_name():
    with pytest.raises(ValueError, match="reactive_rules: unknown 'psychic'"):
        ctl.reactive_rules_id("psychic")
    with pytest.raises(ValueError, match="reactive_rules: unknown 7"):
        ctl.reactive_rules_id(7)
    assert ctl.reactive_rules_id("observation_agent") == ctl.OBSERVATION_AGENT


def test_a_library_from_files_keeps_its_reactive_rules_through_the_store(tmp_path, reference_dir):
    from test_abps_library import cheap_solve

    from fabric_jax.abps.library import LibraryError, library_from_files
    from fabric_jax.abps.store import load_library, save_library
    from fabric_jax.sim import study as st

    d = reference_dir / "robot_models" / "sim_library"
    files = [d / "base.pomdpx", d / "reactive.pomdpx"]
    lib = library_from_files(files, solve_fn=cheap_solve, **st.SIM_REACTIVE)
    np.testing.assert_array_equal(np.asarray(lib.robot_policies.reactive_rules), [ctl.OBSERVATION_AGENT] * 2)
    save_library(tmp_path / "lib.npz", lib)
    back = load_library(tmp_path / "lib.npz")
    np.testing.assert_array_equal(np.asarray(back.robot_policies.reactive_rules), [ctl.OBSERVATION_AGENT] * 2)
    np.testing.assert_allclose(np.asarray(back.robot_policies.reactive_time_limit), 15.0)
    with np.load(tmp_path / "lib.npz") as z:  # a store written before the field: the triggers
        np.savez(tmp_path / "old.npz", **{k: z[k] for k in z.files if k != "reactive_rules"})
    np.testing.assert_array_equal(np.asarray(load_library(tmp_path / "old.npz").robot_policies.reactive_rules), [0, 0])
    with pytest.raises(LibraryError, match="library_from_files: reactive_rules: unknown 'psychic'"):
        library_from_files(files, solve_fn=cheap_solve, reactive_rules="psychic")
