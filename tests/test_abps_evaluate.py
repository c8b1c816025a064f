"""Closed-loop ABPS evaluation: contract columns, regret against the oracle's run on the same seed/task,
what each baseline picks, switching schedules, hazard, unknown/drift humans, within-task switching,
the short-term table, bad input."""

import dataclasses

import jax
import numpy as np
import pytest

from fabric_jax.abps.evaluate import EVAL_METHODS, EvalError, EvalScenario, evaluate, evaluate_log, short_term, tasks_to_within
from fabric_jax.abps.library import library_from_files
from fabric_jax.abps.observation_model import ObservationModel
from fabric_jax.abps.performance import gaussian_model
from fabric_jax.abps.tables import EVALUATION_COLUMNS, SHORT_TERM_COLUMNS
from fabric_jax.humans.model import known_types
from fabric_jax.sim import controllers as ctl
from fabric_jax.sim.rollout import Scenario
from test_abps_library import cheap_solve

SIM = Scenario(max_steps=24)
TYPE_IDS = [0, 9, 15]
# 3 types x 4 policies (base, policy3, policy7, reactive): each type has another best policy;
# the reactive entry has the best mean over types (so "fixed" is the reactive entry)
MU = np.array([[10.0, 2.0, 0.0, 8.0], [0.0, 12.0, 1.0, 8.0], [1.0, 0.0, 11.0, 9.0]])
SG = np.full_like(MU, 3.0)
CFG = EvalScenario(kind="known", n_tasks=6, switch_every=3, oracle_reps=2)
N_SEEDS = 2


@pytest.fixture(scope="module")
def setup(reference_dir):
    d = reference_dir / "robot_models" / "sim_library"
    lib = library_from_files([d / f"{n}.pomdpx" for n in ("base", "policy3", "policy7", "reactive")],
                             solve_fn=cheap_solve)
    kt = known_types()
    traits = np.asarray(kt.traits)[TYPE_IDS]
    names = tuple(kt.names[i] for i in TYPE_IDS)
    rng = np.random.default_rng(0)
    p = rng.dirichlet(np.full(64, 0.3), size=(4, 3))
    obs = ObservationModel(log_probs=np.log(p + 1e-6) - np.log((p + 1e-6).sum(-1, keepdims=True)))
    return lib, gaussian_model(MU, SG), obs, traits, names


def _eval(setup, cfg=CFG, methods=EVAL_METHODS, key=0):
    lib, perf, obs, traits, names = setup
    return evaluate(jax.random.key(key), lib, perf, obs, traits, names, cfg, methods, N_SEEDS, SIM)


@pytest.fixture(scope="module")
def known(setup):
    return _eval(setup)


def test_contract_columns_and_one_row_per_method_seed_task(known):
    assert list(known.columns) == list(EVALUATION_COLUMNS)
    assert len(known) == len(EVAL_METHODS) * N_SEEDS * CFG.n_tasks
    assert (known.groupby(["method", "seed", "task"]).size() == 1).all()
    assert (known.scenario == "known").all()
    assert np.isfinite(known[["utility", "regret", "regret_model", "success_rate"]].to_numpy()).all()
    assert known.belief_true.between(0, 1).all()


def test_regret_is_against_the_oracles_run_on_the_same_seed_and_task(known):
    o = known[known.method == "oracle"].set_index(["seed", "task"])
    assert (o.regret == 0).all()
    for m, d in known.groupby("method"):
        d = d.set_index(["seed", "task"])
        np.testing.assert_allclose(d.oracle_utility, o.utility.loc[d.index])
        np.testing.assert_allclose(d.regret, d.oracle_utility - d.utility, atol=1e-9)
        best = MU[d.true_type].max(1)
        np.testing.assert_allclose(d.regret_model, best - MU[d.true_type, d.policy_id], atol=1e-5)


def test_realised_oracle_is_the_best_fixed_policy_per_human_under_common_random_numbers(setup, known):
    # the oracle keeps one policy per human (segment), and no single-policy method beats it on a segment
    seg = known.assign(segment=known.task // CFG.switch_every)
    o = seg[seg.method == "oracle"]
    assert (o.groupby(["seed", "segment"]).policy_id.nunique() == 1).all()
    np.testing.assert_array_equal(o.oracle_policy_id, o.policy_id)
    for m in ("fixed", "reactive"):
        r = seg[seg.method == m].groupby(["seed", "segment"]).regret.mean()
        assert (r >= -1e-5).all(), (m, r)
    # it is the argmax of every policy's realised segment mean on the evaluated seeds' own keys
    lib, perf, obs, traits, names = setup
    log, info = evaluate_log(jax.random.key(0), lib, perf, obs, traits, names, CFG, ("oracle", "fixed"), N_SEEDS, SIM)
    tab = info["realised_table"]  # (seeds, tasks, K): realised segment means
    np.testing.assert_array_equal(log.policy[info["methods"].index("oracle")], tab.argmax(-1))
    f = info["fixed_policy"]
    np.testing.assert_allclose(tab[..., f].reshape(N_SEEDS, -1, CFG.switch_every).mean(-1),
                               log.utility[info["methods"].index("fixed")].reshape(N_SEEDS, -1, CFG.switch_every)
                               .mean(-1), rtol=1e-5, atol=1e-5)
    assert log.scores.shape == log.policy.shape + (lib.n_policies,)
    np.testing.assert_array_equal(log.scores.argmax(-1), log.policy)
    row = known.iloc[0]
    assert len(row.type_belief) == len(names) and len(row.scores) == lib.n_policies


def test_baselines_pick_what_they_claim(setup, known):
    mo = _eval(setup, CFG.replace(oracle="model"), methods=("oracle",))
    np.testing.assert_array_equal(mo.policy_id, MU[mo.true_type].argmax(1))
    assert (mo.regret == 0).all() and (mo.regret_model == 0).all()
    assert (known[known.method == "fixed"].policy_id == MU.mean(0).argmax()).all()
    assert (known[known.method == "reactive"].policy == "reactive").all()
    # common random numbers: two methods that choose the same policies get the same outcomes
    f = known[known.method == "fixed"].utility.to_numpy()
    r = known[known.method == "reactive"].utility.to_numpy()
    np.testing.assert_array_equal(f, r)


def test_known_types_switch_every_n_tasks_in_random_order(known):
    d = known[known.method == "ei"]
    for _, s in d.groupby("seed"):
        s = s.sort_values("task")
        np.testing.assert_array_equal(s.switch, [True, False, False, True, False, False])
        tt = s.true_type.to_numpy()
        assert tt[0] == tt[1] == tt[2] and tt[3] == tt[4] == tt[5] and tt[0] != tt[3]
        assert list(s.type_name) == [known_types().names[TYPE_IDS[t]] for t in tt]
    assert not d.policy_changed[d.task == 0].any()


def test_given_order_reproducibility_and_hazard_one(setup, known):
    names = setup[4]
    df = _eval(setup, CFG.replace(order=(names[2], 0)), methods=("ei", "greedy", "fixed"))
    np.testing.assert_array_equal(df[df.seed == 0].sort_values(["method", "task"]).true_type[:6], [2, 2, 2, 0, 0, 0])
    again = _eval(setup)
    np.testing.assert_array_equal(again.utility, known.utility)
    np.testing.assert_array_equal(again.policy_id, known.policy_id)
    # hazard 1: the belief is uniform at every selection, so greedy = the best mean policy (= fixed)
    h1 = _eval(setup, CFG.replace(hazard=1.0), methods=("greedy", "fixed"))
    np.testing.assert_array_equal(h1[h1.method == "greedy"].policy_id, h1[h1.method == "fixed"].policy_id)


def test_unknown_and_drifting_humans(setup):
    for kind in ("unknown", "drift"):
        df = _eval(setup, CFG.replace(kind=kind), methods=("ei", "oracle", "random"))
        assert list(df.columns) == list(EVALUATION_COLUMNS) and (df.scenario == kind).all()
        assert (df.true_type == -1).all() and df.belief_true.isna().all()
        assert (df.regret_model >= -1e-9).all()
        assert (df[df.method == "oracle"].regret == 0).all()
    assert set(df.type_name) == {"drift"}


def test_within_task_switching_changes_policies_only_for_belief_methods(setup):
    lib, perf, obs, traits, names = setup
    cfg = CFG.replace(within_task=True, switch_margin=-1e9, subtask_max_steps=12)
    log, info = evaluate_log(jax.random.key(0), lib, perf, obs, traits, names, cfg, EVAL_METHODS, N_SEEDS, SIM)
    sw = {m: int(log.n_within_switches[info["methods"].index(m)].sum()) for m in info["methods"]}
    for m in ("fixed", "oracle", "reactive", "random", "thompson"):
        assert sw[m] == 0, m
    assert sw["greedy"] + sw["ei"] + sw["ucb"] + sw["pi"] > 0
    assert np.all(np.isfinite(log.utility)) and np.all((log.success_rate >= 0) & (log.success_rate <= 1))
    assert np.all(log.n_steps > 0)
    changed = log.policy_changed
    assert np.all(changed[log.n_within_switches > 0])


def test_tasks_to_within_the_oracle(known):
    assert tasks_to_within(known, "oracle") == 1
    t = tasks_to_within(known, "ei", tol=1e9)
    assert t == 1


def test_short_term_table(setup):
    lib, _, _, traits, names = setup
    st = short_term(jax.random.key(0), lib, traits, names, n_tasks=2, n_seeds=2, sim_scenario=SIM)
    assert list(st.columns) == list(SHORT_TERM_COLUMNS)
    assert len(st) == 3 * len(names) * 2 * 2
    assert set(st.controller) == {"proactive", "reactive", "alone"} and set(st.type) == set(names)
    alone = st[st.controller == "alone"]
    # no robot: every success is the human's
    assert (alone[alone.success_rate > 0].human_contribution == 1).all()
    assert st.task_success.dtype == bool and st.warnings.dtype == np.int64
    # one implementation with the fidelity stage's comparison: common random numbers across the controllers
    from fabric_jax.fidelity.short_term import short_term_rollouts

    take = lambda i: jax.tree_util.tree_map(lambda x: np.asarray(x)[i], lib.robot_policies)  # noqa: E731
    react = take(lib.index("reactive"))
    react = react if int(np.asarray(react.kind)) == ctl.REACTIVE else None
    ref = short_term_rollouts(jax.random.key(0), take(lib.index("base")), react, traits,
                              dataclasses.replace(SIM, n_tasks=2, obs_model=lib.obs_model), n_seeds=2, type_names=names)
    np.testing.assert_array_equal(st.utility.to_numpy(), ref.utility.to_numpy())


@pytest.mark.parametrize("change, msg", [
    (dict(methods=("ei", "magic")), "unknown method"),
    (dict(methods=()), "no methods"),
    (dict(n_seeds=0), "n_seeds"),
    (dict(perf=gaussian_model(MU[:, :3], SG[:, :3])), "3 policies"),
    (dict(perf=gaussian_model(MU[:2], SG[:2])), "mismatched models|types"),
    (dict(obs=ObservationModel(log_probs=np.full((4, 3, 63), -np.log(63.0)))), "63 codes"),
    (dict(cfg=CFG.replace(order=("nobody",))), "unknown type name"),
    (dict(cfg=CFG.replace(order=(7,))), "outside"),
])
def test_bad_evaluation_input_is_refused(setup, change, msg):
    lib, perf, obs, traits, names = setup
    a = dict(perf=perf, obs=obs, cfg=CFG, methods=EVAL_METHODS, n_seeds=N_SEEDS)
    a.update(change)
    with pytest.raises(EvalError, match=msg):
        evaluate(jax.random.key(0), lib, a["perf"], a["obs"], traits, names, a["cfg"], a["methods"], a["n_seeds"], SIM)


def test_bad_scenarios_are_refused(setup, reference_dir):
    for kw, msg in ((dict(hazard=2.0), "hazard"), (dict(kind="x"), "kind"), (dict(switch_every=0), "switch_every"),
                    (dict(order="sorted"), "order"), (dict(drift_start=(0.1, 2.0, 0.5, 0.5)), "drift_start"),
                    (dict(oracle="best"), "oracle")):
        with pytest.raises(EvalError, match=msg):
            EvalScenario(**kw)
    d = reference_dir / "robot_models" / "sim_library"
    lib, perf, obs, traits, names = setup
    no_react = library_from_files([d / f"{n}.pomdpx" for n in ("base", "policy3", "policy7", "policy8")],
                                  solve_fn=cheap_solve)
    with pytest.raises(EvalError, match="reactive"):
        evaluate(jax.random.key(0), no_react, perf, obs, traits, names, CFG, ("reactive",), 1, SIM)
