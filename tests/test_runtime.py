"""Runtime core: trigger state machine, decision queue, numpy FABRIC agent, persisted type belief."""

import dataclasses
import json
import math

import numpy as np
import pytest

from fabric_jax.artifacts import ArtifactError, load_artifacts
from fabric_jax.runtime.core import (
    FabricAgent,
    Lookahead,
    belief_update,
    policy_lookup,
    select_policy,
    selection_scores,
    type_belief_update,
)
from fabric_jax.runtime.synthetic import OBSERVABLES, write_random_export
from fabric_jax.runtime.trigger import (
    DecisionQueue,
    Request,
    TriggerConfig,
    TriggerState,
    next_deadline,
    on_observation,
    on_timer,
    set_moving,
)

CFG = TriggerConfig.from_observables(OBSERVABLES)
W, TRAY, LOOK = OBSERVABLES.index("warning"), OBSERVABLES.index("subtask_success"), OBSERVABLES.index("looking_around")


def vec(*on):
    v = [False] * len(OBSERVABLES)
    for name in on:
        v[OBSERVABLES.index(name)] = True
    return v


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    return write_random_export(tmp_path_factory.mktemp("rt") / "export", seed=5)


@pytest.fixture(scope="module")
def art(export):
    return load_artifacts(export)


# --------------------------------------------------------------------------- trigger logic


def test_trigger_config_reads_positions_from_names():
    assert CFG.warning == (W,)
    assert set(CFG.tray) == {OBSERVABLES.index(n) for n in ("task_success", "task_fail", "subtask_success", "subtask_fail")}
    assert set(CFG.action) == {OBSERVABLES.index(n) for n in ("human_detected", "looking_around", "grasp_attempt", "idle")}
    with pytest.raises(ValueError, match="timeout"):
        TriggerConfig.from_observables(OBSERVABLES, timeout=0)


def test_first_observation_decides_then_same_observation_waits_for_the_timeout():
    s, d, r = on_observation(TriggerState(), CFG, vec("human_detected"), 10.0)
    assert (d, r) == (True, "first_observation")
    s, d, r = on_observation(s, CFG, vec("human_detected"), 12.9)
    assert (d, r) == (False, None)
    assert next_deadline(s, CFG) == 13.0
    s, d, r = on_observation(s, CFG, vec("human_detected"), 13.0)
    assert (d, r) == (True, "timeout")
    assert next_deadline(s, CFG) == 16.0


def test_change_of_recognised_action_decides():
    s, _, _ = on_observation(TriggerState(), CFG, vec("human_detected"), 0.0)
    s, d, r = on_observation(s, CFG, vec("human_detected", "looking_around"), 0.5)
    assert (d, r) == (True, "action_change")
    s, d, r = on_observation(s, CFG, vec("human_detected", "looking_around"), 0.6)
    assert not d


def test_warning_and_tray_interrupt_on_rising_edge_only():
    s, _, _ = on_observation(TriggerState(), CFG, vec("human_detected"), 0.0)
    s, d, r = on_observation(s, CFG, vec("human_detected", "warning"), 0.1)
    assert (d, r) == (True, "warning")
    s, d, r = on_observation(s, CFG, vec("human_detected", "warning"), 0.2)
    assert not d  # still the same warning
    s, d, r = on_observation(s, CFG, vec("human_detected", "subtask_success"), 0.3)
    assert (d, r) == (True, "tray_update")


def test_warning_while_moving_asks_for_a_cancel():
    s, _, _ = on_observation(TriggerState(), CFG, vec("human_detected"), 0.0)
    s = set_moving(s, True)
    s, d, r = on_observation(s, CFG, vec("human_detected", "warning"), 0.1)
    assert (d, r) == (True, "warning_cancel")


def test_timer_fires_only_after_the_timeout_and_only_after_an_observation():
    assert on_timer(TriggerState(), CFG, 100.0)[1] is False
    s, _, _ = on_observation(TriggerState(), CFG, vec(), 1.0)
    assert on_timer(s, CFG, 3.99)[1] is False
    s2, d, r = on_timer(s, CFG, 4.0)
    assert (d, r) == (True, "timeout") and s2.last_decision_t == 4.0
    assert on_timer(s2, CFG, 6.5)[1] is False


def test_queue_latest_wins_and_interrupts_jump_the_queue():
    q = DecisionQueue()
    q.push(Request((False,), 1.0, "action_change"))
    q.push(Request((True,), 2.0, "timeout"))
    q.refresh((True, True), 2.5)
    r = q.pop()
    assert (r.reason, r.t, r.obs) == ("timeout", 2.5, (True, True)) and q.pop() is None
    q.push(Request((), 3.0, "action_change"))
    q.push(Request((), 3.1, "warning"))
    q.push(Request((), 3.2, "tray_update"))
    q.push(Request((), 3.3, "action_change"))
    assert len(q) == 3
    assert [q.pop().reason for _ in range(3)] == ["warning", "tray_update", "action_change"]
    assert q.pop() is None


# --------------------------------------------------------------------------- numerics


def test_belief_update_matches_bayes_rule_and_recovers_from_impossible_observation(art):
    m = art.models[0]
    rng = np.random.default_rng(0)
    b = rng.dirichlet(np.ones(m.n_states))
    for a in range(m.n_actions):
        for z in range(m.n_obs):
            nb, p, rec = belief_update(m, b, a, z)
            ref = np.array([m.O[a, s2, z] * sum(m.T[a, s, s2] * b[s] for s in range(m.n_states)) for s2 in range(m.n_states)])
            assert math.isclose(p, ref.sum(), rel_tol=1e-12) and not rec
            np.testing.assert_allclose(nb, ref / ref.sum(), rtol=1e-12)
    O = m.O.copy()
    O[1, :, 3] = 0.0  # no state can emit z=3 under a=1: the observation is ignored
    nb, p, rec = belief_update(dataclasses.replace(m, O=O), b, 1, 3)
    assert rec and p == 0.0
    np.testing.assert_allclose(nb, b @ m.T[1])


def test_policy_lookup_ignores_invalid_vectors():
    alphas = np.array([[1.0, 0.0], [0.0, 1.0], [100.0, 100.0]])
    actions = np.array([3, 4, 0])
    valid = np.array([True, True, False])
    assert policy_lookup(alphas, actions, valid, np.array([0.8, 0.2]))[:2] == (3, 0.8)
    assert policy_lookup(alphas, actions, valid, np.array([0.1, 0.9]))[0] == 4


def test_lookahead_depth_one_is_the_one_step_backup(art):
    m, p = art.models[1], art.policies[1]
    la = Lookahead(m, p, budget_s=10.0, max_depth=1)
    b = m.b0
    r = (m.T * m.R).sum(-1)
    alphas = p.alphas[p.valid]
    q = np.zeros(m.n_actions)
    for a in range(m.n_actions):
        q[a] = b @ r[a]
        for z in range(m.n_obs):
            nb, pz, rec = belief_update(m, b, a, z)
            if not rec:
                q[a] += m.gamma * pz * (alphas @ nb).max()
    a, v, st = la.decide(b)
    assert st["depth"] == 1 and a == int(np.argmax(q))
    assert math.isclose(v, q.max(), rel_tol=1e-10)
    a2, _, st2 = Lookahead(m, p, budget_s=10.0, max_depth=2).decide(b)
    assert st2["depth"] == 2 and 0 <= a2 < m.n_actions
    # a zero budget still answers, at depth 1
    assert Lookahead(m, p, budget_s=0.0, max_depth=3).decide(b)[2]["depth"] == 1


def test_selection_and_type_belief_agree_with_the_jax_abps(art):
    jnp = pytest.importorskip("jax.numpy")
    from fabric_jax.abps.observation_model import ObservationModel
    from fabric_jax.abps.performance import gaussian_model
    from fabric_jax.abps.selection import policy_scores, SelectionConfig
    from fabric_jax.abps.type_belief import type_belief_update as jax_tbu

    mu, sigma, lp = art.abps["mu"], art.abps["sigma"], art.abps["obs_log_probs"]
    pm = gaussian_model(mu, sigma, sigma_floor=1e-6)
    rng = np.random.default_rng(1)
    belief = rng.dirichlet(np.ones(mu.shape[0]))
    for method in ("ei", "pi", "greedy", "ucb"):
        ref = np.asarray(policy_scores(method, None, jnp.asarray(belief), pm, config=SelectionConfig()))
        np.testing.assert_allclose(selection_scores(method, belief, mu, sigma), ref, rtol=1e-4, atol=1e-5)
    om = ObservationModel(jnp.asarray(lp, jnp.float32))
    codes = rng.integers(0, lp.shape[2], 30)
    log_b = np.log(belief)
    ours, rec = type_belief_update(lp, log_b, 2, codes, hazard=0.05)
    theirs = jax_tbu(om, jnp.asarray(log_b, jnp.float32), 2, jnp.asarray(codes), hazard=0.05)
    theirs = theirs[0] if isinstance(theirs, tuple) else theirs
    np.testing.assert_allclose(np.exp(ours), np.exp(np.asarray(theirs)), atol=1e-4)
    assert rec == 0


def test_type_belief_collapse_restarts_from_uniform():
    with np.errstate(divide="ignore"):
        lp = np.log(np.array([[[1.0, 0.0], [0.0, 1.0]]]))  # 1 policy, 2 types, 2 codes
        excluded = np.log([1.0, 0.0])
    post, rec = type_belief_update(lp, excluded, 0, [1])  # evidence for the excluded type
    assert rec == 1 and np.allclose(np.exp(post), [0.0, 1.0])
    post, rec = type_belief_update(lp, np.log([0.5, 0.5]), 0, [0, 1])  # each code rules out one type
    assert rec == 2 and np.allclose(np.exp(post), [0.5, 0.5])


def test_thompson_selection_is_reproducible_with_a_seed(art):
    mu, sigma = art.abps["mu"], art.abps["sigma"]
    b = np.full(mu.shape[0], 1 / mu.shape[0])
    picks = [select_policy("thompson", b, mu, sigma, np.random.default_rng(7)) for _ in range(2)]
    assert picks[0] == picks[1]
    with pytest.raises(ValueError, match="unknown selection method"):
        select_policy("nope", b, mu, sigma)


# --------------------------------------------------------------------------- the agent


def _run_task(agent, n=8, seed=0):
    rng = np.random.default_rng(seed)
    agent.start_task()
    decisions = [agent.decide(rng.random(9) < 0.3, float(i), "timeout") for i in range(n)]
    return decisions, agent.end_task()


def test_agent_runs_algorithm_one(art):
    agent = FabricAgent(art)
    decisions, end = _run_task(agent)
    assert all(d.action in art.models[d.policy_index].actions for d in decisions)
    assert all(math.isclose(sum(d.belief), 1.0, rel_tol=1e-9) for d in decisions)
    assert [d.step for d in decisions] == list(range(1, 9))
    assert end["steps"] == 8 and math.isclose(sum(end["type_belief"]), 1.0, rel_tol=1e-9)
    assert not np.allclose(end["type_belief"], 1 / len(art.type_names))  # evidence moved it
    assert agent.tasks_completed == 1 and not agent.in_task


def test_forced_cancel_and_lookahead_agent(art):
    agent = FabricAgent(art, lookahead=True, lookahead_budget_s=1.0, lookahead_depth=2)
    agent.start_task()
    d = agent.decide(vec("human_detected"), 0.0, "first_observation")
    assert d.method == "lookahead" and d.depth == 2
    d = agent.decide(vec("warning"), 0.1, "warning_cancel", force_cancel=True)
    assert (d.action, d.method) == ("cancel", "cancel")


def test_type_belief_persists_across_restarts(art, tmp_path):
    sf = tmp_path / "worker.json"
    a1 = FabricAgent(art, state_file=sf)
    _run_task(a1, seed=3)
    _run_task(a1, seed=4)
    a2 = FabricAgent(art, state_file=sf)
    np.testing.assert_allclose(a2.type_belief, a1.type_belief, rtol=1e-12)
    assert a2.tasks_completed == 2
    assert a2.start_task()["policy_index"] == select_policy("ei", a1.type_belief, art.abps["mu"], art.abps["sigma"])
    assert [p.name for p in tmp_path.iterdir()] == ["worker.json"]  # no temporary left behind


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda d: d.update(schema_version=9), "schema_version"),
        (lambda d: d.update(type_names=["x"]), "type_names"),
        (lambda d: d["log_belief"].__setitem__(0, 5.0), "log_belief"),
        (lambda d: d.update(tasks_completed=-1), "tasks_completed"),
    ],
)
def test_bad_state_file_is_refused_naming_the_field(art, tmp_path, edit, field):
    sf = tmp_path / "worker.json"
    _run_task(FabricAgent(art, state_file=sf))
    d = json.loads(sf.read_text())
    edit(d)
    sf.write_text(json.dumps(d))
    with pytest.raises(ArtifactError) as e:
        FabricAgent(art, state_file=sf)
    assert e.value.field == field and str(sf) in str(e.value)
    sf.write_text("{trunc")
    with pytest.raises(ArtifactError, match="unreadable"):
        FabricAgent(art, state_file=sf)


# --------------------------------------------------------------------------- the deployed robot is the evaluated one


def _with_impossible_observations(art):
    """The export's models edited so a task meets both zero-probability cases: no state can reach
    the last state s*, which alone emits class 0 (P(z=0 | b, a) = 0: the smoothed posterior moves to
    s*), and no state emits class 1 under action 1 (the observation is ignored)."""
    models = []
    for m in art.models:
        T, O = m.T.copy(), m.O.copy()
        T[:, :, -1] = 0.0
        T /= T.sum(-1, keepdims=True)
        O[:, :, 0] = 0.0
        O[:, -1, 0] = 0.5
        O[1, :, 1] = 0.0
        O /= O.sum(-1, keepdims=True)
        models.append(dataclasses.replace(m, T=T, O=O))
    return dataclasses.replace(art, models=tuple(models))


def test_agent_equals_the_offline_code_step_by_step_including_recoveries(art):
    """FabricAgent (numpy) against solvers.belief / solvers.policy / abps (jax) on the same export:
    selected policy, state belief and action at every decision, type belief after every task."""
    jax = pytest.importorskip("jax")
    jnp = jax.numpy
    from fabric_jax.abps.observation_model import ObservationModel
    from fabric_jax.abps.performance import gaussian_model
    from fabric_jax.abps.selection import policy_scores
    from fabric_jax.abps.type_belief import type_belief_update as offline_tbu
    from fabric_jax.models.pomdp import POMDP
    from fabric_jax.solvers.belief import belief_update as offline_bu
    from fabric_jax.solvers.policy import Policy, policy_action

    art = _with_impossible_observations(art)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    pomdps = [POMDP(f32(m.T), f32(m.O), f32(m.R), f32(m.gamma), f32(m.b0)) for m in art.models]
    pols = [Policy(f32(p.alphas), jnp.asarray(p.actions, jnp.int32), jnp.asarray(p.valid), 0.0, 0.0, 0, True)
            for p in art.policies]
    pm = gaussian_model(art.abps["mu"], art.abps["sigma"], sigma_floor=1e-6)
    om = ObservationModel(f32(art.abps["obs_log_probs"]))
    agent = FabricAgent(art, method="ei")
    rng = np.random.default_rng(11)
    lb_off = jnp.full((len(art.type_names),), -math.log(len(art.type_names)), jnp.float32)
    n_rec = n_checked = 0
    for task in range(3):
        start = agent.start_task()
        scores = np.asarray(policy_scores("ei", None, jnp.exp(lb_off), pm))
        top2 = np.sort(scores)[-2:]
        if top2[1] - top2[0] > 1e-4:
            assert start["policy_index"] == int(np.argmax(scores)), f"task {task}"
        i = start["policy_index"]
        m, p, b_off, last = art.models[i], art.policies[i], pomdps[i].b0, art.models[i].actions.index("idle")
        codes = []
        for step in range(15):
            obs = rng.random(9) < 0.3
            d = agent.decide(obs, float(step), "timeout")
            off = offline_bu(pomdps[i], b_off, last, d.obs_class)
            assert d.recovered == bool(off.recovered), f"task {task} step {step}"
            np.testing.assert_allclose(d.belief, np.asarray(off.belief), atol=1e-4, err_msg=f"task {task} step {step}")
            vals = np.sort(np.where(p.valid, p.alphas @ np.asarray(d.belief), -np.inf))[-2:]
            if vals[1] - vals[0] > 1e-3:
                assert d.action_index == int(policy_action(pols[i], off.belief)), f"task {task} step {step}"
                n_checked += 1
            n_rec += d.recovered
            b_off, last = off.belief, d.action_index
            codes.append(d.abps_code)
        end = agent.end_task()
        lb_off, info = offline_tbu(om, lb_off, i, jnp.asarray(codes, jnp.int32), hazard=agent.hazard)
        assert end["recovery"] == int(info.recovery)
        np.testing.assert_allclose(end["type_belief"], np.exp(np.asarray(lb_off)), atol=1e-4)
    assert n_rec >= 3 and n_checked >= 30, (n_rec, n_checked)
