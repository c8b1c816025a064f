"""Humans acting on a belief (``HumanConfig.belief_weight``): the original's DESPOT humans' 0.6 / 0.4
particle filter."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.fidelity.human_actions import HumanActionSequences, human_action_counts, human_action_sequences, \
    sequence_loglik
from fabric_jax.humans import model as M
from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES
from fabric_jax.humans.spec import state as s_
from fabric_jax.sim import study as st

S = len(HUMAN_STATES)
BELIEF = st.simulation_human_config(**st.SIM_BELIEF_HUMANS)  # the likelihood-best humans acting on a belief


@pytest.fixture(scope="module")
def typ():
    _, files = st.simulation_files()
    return M.load_reference_type(files[st.SIM_TYPES.index("distracted_noncollaborative")])


@pytest.fixture(scope="module")
def params(typ):
    """The belief humans (``SIM_BELIEF_HUMANS``) of that type: (config, params)."""
    cfg = BELIEF
    return cfg, jax.jit(lambda t: M.make_params(t, None, cfg))(typ)


def test_human_belief_puts_the_weight_off_the_known_state_on_the_prediction():
    pred = np.zeros(S)
    pred[[s_("Evaluating"), s_("NoAttention"), s_("Tired")]] = 0.5, 0.3, 0.2
    belief = jax.jit(M.human_belief, static_argnums=2)
    b = np.asarray(belief(pred, s_("Evaluating"), 0.4))
    assert b[s_("Evaluating")] == pytest.approx(0.6)  # the known state's own predicted mass is not counted twice
    assert b[s_("NoAttention")] == pytest.approx(0.4 * 0.6) and b[s_("Tired")] == pytest.approx(0.4 * 0.4)
    assert b.sum() == pytest.approx(1.0)
    only = np.asarray(belief(np.eye(S)[s_("Tired")], s_("Tired"), 0.4))
    np.testing.assert_allclose(only, np.eye(S)[s_("Tired")])  # nothing predicted elsewhere: it knows its state


def test_belief_humans_are_checked(params):
    with pytest.raises(ValueError, match="belief_weight"):
        M.HumanConfig(rules=M.MC_SAMPLER_RULES, belief_weight=1.0)
    with pytest.raises(ValueError, match="sampler"):
        M.HumanConfig(belief_weight=0.4)  # the user study's rules act on the known state
    cfg, p = params
    assert p.belief_weight == cfg.belief_weight > 0
    with pytest.raises(ValueError, match="HumanState.belief"):
        jax.jit(lambda k: M.human_step(k, p, M.initial_state(), 0))(jax.random.PRNGKey(0))
    h = M.start_task(M.initial_state(), cfg)
    np.testing.assert_allclose(np.asarray(h.belief), np.eye(S)[s_("TaskHuman")])
    assert M.start_task(M.initial_state(), M.HumanConfig()).belief is None  # other humans track none


def _simulated_sequences(p, cfg, n_tasks=400, n_steps=6, seed=2):
    """Sequences of (state acted in, action) of one sampler human against an idle robot, as the logs hold them."""

    def task(k):
        def body(h, kk):
            s = h.s
            h2, a = M.human_step(kk, p, h, 0)
            return h2, (s, a)

        _, (ss, aa) = jax.lax.scan(body, M.start_task(M.initial_state(), cfg), jax.random.split(k, n_steps))
        return ss, aa

    ss, aa = jax.jit(jax.vmap(task))(jax.random.split(jax.random.PRNGKey(seed), n_tasks))
    ss, aa = np.asarray(ss), np.asarray(aa)
    ended = np.cumsum(np.isin(ss, M.TERMINAL_STATES), axis=1) > 0  # a task ends in GlobalSuccess
    ss, aa = np.where(ended, -1, ss), np.where(ended, -1, aa)
    z = np.zeros(n_tasks, np.int64)
    return HumanActionSequences(z, z, ss, aa, ("p",), ("t",), HUMAN_STATES, HUMAN_ACTIONS)


def test_sequence_loglik_recovers_the_belief_weight_the_simulator_acted_on(typ):
    """Sequences simulated with belief humans (weight 0.4) score best at 0.4, and a human that knows
    its state scores them worse: the simulator (``human_step``: the action drawn from ``belief_action_probs`` of
    ``human_belief``, the belief moved by ``predict_belief``) and the likelihood share the belief (one formula)."""
    cfg = st.simulation_human_config(**dict(st.SIM_BELIEF_HUMANS, belief_weight=0.4))
    p = jax.jit(lambda t: M.make_params(t, None, cfg))(typ)
    seqs = _simulated_sequences(p, cfg)
    ll = {w: sequence_loglik(p.Q[None], p.T[None], cfg.temperature, cfg.epsilon, w, seqs) for w in (0.0, 0.4, 0.8)}
    assert ll[0.4] > ll[0.0] + 0.02 and ll[0.4] > ll[0.8], ll
    with pytest.raises(ValueError, match="belief_weight"):
        sequence_loglik(p.Q[None], p.T[None], 1.0, 0.0, 1.0, seqs)
    with pytest.raises(ValueError, match="Q"):
        sequence_loglik(p.Q, p.T, 1.0, 0.0, 0.4, seqs)


def test_shipped_sequences_are_the_shipped_counts():
    seqs = human_action_sequences()
    assert len(seqs.policy) == 5616
    np.testing.assert_array_equal(seqs.counts(), human_action_counts().counts)
    # tasks start in TaskHuman (start_task's belief); 13 of 5,616 logged a last action of the task before first
    assert (seqs.states[:, 0] == s_("TaskHuman")).sum() == len(seqs.policy) - 13


def test_the_original_logs_prefer_the_belief_on_a_fit_cell(params):
    """One fit-half cell of the shipped logs: the belief humans explain its actions better than the same planner
    knowing its state (the per-state action probabilities move toward the logged ones)."""
    from fabric_jax.fidelity.metrics import cell_split

    seqs = human_action_sequences()
    fit = cell_split(len(seqs.policy_names), len(seqs.type_names))
    j = st.SIM_TYPES.index("distracted_noncollaborative")
    one = np.zeros_like(fit)
    one[0, j] = fit[0, j]
    one[1, j] = fit[1, j]
    assert one.any()
    cfg, p = params  # distracted_noncollaborative
    Q = jnp.zeros((len(seqs.type_names),) + p.Q.shape).at[j].set(p.Q)
    T = jnp.broadcast_to(p.T, (len(seqs.type_names),) + p.T.shape)
    w = sequence_loglik(Q, T, cfg.temperature, cfg.epsilon, cfg.belief_weight, seqs, one)
    known = sequence_loglik(Q, T, cfg.temperature, cfg.epsilon, 0.0, seqs, one)
    assert w > known + 0.05, (w, known)


def test_belief_humans_explain_the_logged_sequences_better_than_the_study_humans():
    """Held-out half of the cells: ``SIM_BELIEF_HUMANS`` (the simulation study's planned humans acting on a belief)
    against ``SIM_STATE_HUMANS`` (those that know their state, the logged-action humans' prior); the sequence score of
    a human without belief is the counts' score (one likelihood, two layouts)."""
    from fabric_jax.abps.library import types_from_files
    from fabric_jax.fidelity.human_actions import action_loglik
    from fabric_jax.fidelity.metrics import cell_split

    humans, _ = types_from_files(st.simulation_files()[1])
    seqs = human_action_sequences()
    held = ~cell_split(len(seqs.policy_names), len(seqs.type_names))
    assert st.simulation_human_config(**st.SIM_LOGGED_HUMANS) == st.simulation_human_config()  # the study's humans
    study = st.simulation_human_config(**st.SIM_STATE_HUMANS)
    pb, ps = (M.make_params_batch(humans, config=c) for c in (BELIEF, study))
    lb = sequence_loglik(pb.Q, humans.T, BELIEF.temperature, BELIEF.epsilon, BELIEF.belief_weight, seqs, held)
    ls = sequence_loglik(ps.Q, humans.T, study.temperature, study.epsilon, 0.0, seqs, held)
    assert ls == pytest.approx(action_loglik(np.asarray(M.executed_action_probs(ps.pi, study.rules)),
                                             human_action_counts().counts, held), abs=1e-4)
    assert lb > ls + 0.1, (lb, ls)
