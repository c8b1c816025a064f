"""The user study's short-term comparison on small grids (issue 14): the task rule that a cube the human gave up on
stays on the belt for the robot, and the directions of the user-study targets with a solved A-POMDP
(proactive / reactive / alone, common random numbers). The full-size values are the benchmark's
(``benchmarks/bench_fidelity.py --no-sim``); here the orderings on 16 types x 2 seeds x 3 tasks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax import fidelity
from fabric_jax.fidelity.short_term import paired_tests, short_term_rollouts, user_study_targets
from fabric_jax.humans.model import HumanConfig, TableType, known_types
from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES
from fabric_jax.models.library import user_study_apomdp
from fabric_jax.models.pomdp import stack
from fabric_jax.sim import controllers as ctl
from fabric_jax.sim import study as st
from fabric_jax.sim.tasks import TaskConfigError, default_task_config
from test_abps_library import cheap_solve

HC = HumanConfig(temperature=0.5, epsilon=0.0)  # the pipeline's humans defaults


def _quitter() -> TableType:
    """A human who gives up on every cube: each action leads to GlobalFail; it prefers idling (never warns)."""
    S, A = len(HUMAN_STATES), len(HUMAN_ACTIONS)
    T = np.zeros((A, S, S), np.float32)
    T[..., HUMAN_STATES.index("GlobalFail")] = 1.0
    R = np.zeros((A, S, S), np.float32)
    R[HUMAN_ACTIONS.index("idle")] = 1.0
    b0 = np.eye(S, dtype=np.float32)[HUMAN_STATES.index("TaskHuman")]
    one = TableType(T=jnp.asarray(T), R=jnp.asarray(R), gamma=jnp.float32(0.9), b0=jnp.asarray(b0),
                    traits=jnp.full((4,), 0.5, jnp.float32))
    return jax.tree_util.tree_map(lambda x: x[None], one)


def _cheap_proactive():
    m = user_study_apomdp()
    pol = jax.tree_util.tree_map(lambda x: x[0], cheap_solve(stack([m]), jax.random.PRNGKey(0)))
    return ctl.make_robot_policy(ctl.APOMDP, m, pol)


def test_give_up_fails_must_be_a_bool():
    with pytest.raises(TaskConfigError, match="give_up_fails"):
        default_task_config().replace(give_up_fails=1)
    assert default_task_config().give_up_fails is False  # the physical setup's rule
    assert st.simulation_task_config().give_up_fails is True  # the simulation study's, unchanged


@pytest.mark.parametrize("give_up_fails", [True, False])
def test_a_cube_the_human_gave_up_on_waits_for_the_robot(give_up_fails):
    tc = default_task_config().replace(give_up_fails=give_up_fails)
    sc = st.user_study_scenario(n_tasks=1, max_steps=48, human_config=HumanConfig(temperature=0.0, epsilon=0.0),
                                task_config=tc)
    env = st.setting_env_params("user_study", sc)
    wait = float(env.event.wait_time)
    t = short_term_rollouts(jax.random.PRNGKey(3), _cheap_proactive(), None, _quitter(), sc, n_seeds=4,
                            env_params=env)
    react, alone = t[t.controller == "reactive"], t[t.controller == "alone"]
    assert not alone.task_success.any() and (alone.robot_placements == 0).all()
    step = float(env.same_action_timeout + env.decision_latency)
    if give_up_fails:
        # a cube fails at the human's first step unless the robot already holds it (the reactive robot grasps at
        # once after a failed subtask): the task fails within 3 cubes alone, with at most 2 take-overs beside it
        assert not react.task_success.any() and (react.robot_placements <= 2).all()
        assert (alone.duration <= 3 * step + 1e-3).all()
    else:
        # the cube waits: alone it runs off after the belt's wait; the reactive robot takes it over in time
        assert (alone.duration >= 3 * wait).all()
        assert react.task_success.mean() >= 0.75
        assert (react.robot_placements >= 7).mean() >= 0.75
        assert (react.robot_placements_ok.sum() / react.robot_placements.sum()) >= 0.9


@pytest.fixture(scope="module")
def table():
    """The short-term table of the user study (calibrated world, PBVI-solved proactive A-POMDP), small grid."""
    from fabric_jax.solvers.pbvi import PBVIConfig, solve_pomdp_batch

    m = user_study_apomdp()
    pol = solve_pomdp_batch(stack([m]), PBVIConfig(n_beliefs=64, n_alphas=128, max_iter=200, tol=0.01),
                            jax.random.PRNGKey(0))
    rp = ctl.make_robot_policy(ctl.APOMDP, m, jax.tree_util.tree_map(lambda x: x[0], pol))
    sc = st.user_study_scenario(n_tasks=3, max_steps=64, human_config=HC)
    env = st.setting_env_params("user_study", sc, calibrated=False)
    if fidelity.has_calibration():
        env = fidelity.calibrated_env_params(env, setting="user_study")
    kt = known_types()
    return short_term_rollouts(jax.random.PRNGKey(1), rp, None, np.asarray(kt.traits), sc, n_seeds=2,
                               type_names=kt.names, env_params=env)


def test_user_study_orderings_on_a_small_grid(table):
    means = table.groupby("controller")[["task_success", "warnings", "utility", "human_contribution",
                                         "efficiency"]].mean()
    p, r, a = (means.loc[c] for c in ("proactive", "reactive", "alone"))
    # both robots raise task success well above the human alone's (the study: +41 % / +35 %)
    assert p.task_success >= 1.3 * a.task_success and r.task_success >= 1.3 * a.task_success, means
    # the proactive robot succeeds at least as often as the reactive one (issue 14's first user-study target;
    # on this grid 0.615 vs 0.573, and 0.396 vs 0.500 under the old rule that a give-up fails the cube at once)
    assert p.task_success >= r.task_success, means
    # the reactive robot draws far more warnings and less reward; the human contributes more with the proactive
    assert r.warnings >= 1.5 * p.warnings, means
    assert p.utility > 0 > r.utility, means
    assert p.human_contribution > r.human_contribution and p.efficiency > r.efficiency, means
    tgt = user_study_targets(table)
    assert tgt["takeovers_ge_95pct_ok"]["value"] >= 0.9
    pr = paired_tests(table).set_index("metric")
    assert pr.loc["human_contribution", "wilcoxon_p"] < 0.05 and pr.loc["human_contribution", "mean_diff"] > 0

