"""Fidelity machinery: the shipped reference, the histogram/ranking metrics and the paired short-term tests."""

import json
import math

import numpy as np
import pandas as pd
import pytest

from fabric_jax.fidelity import metrics as fm
from fabric_jax.fidelity.reference import (ReferenceError, convert_mat, defective_tasks, load_reference_defects,
                                           load_reference_json, reference_defects, reference_models)
from fabric_jax.fidelity.short_term import paired_tests, stack_controllers, unit_means, user_study_targets
from fabric_jax.sim import controllers as ctl
from tests.cheap_policy import controller_library


# ----------------------------------------------------------------------------- reference


def test_shipped_reference_equals_the_mat_file(reference_dir, tmp_path):
    mat = reference_dir / "abps" / "sim_exp4_7000t.mat"
    d = convert_mat(mat, tmp_path / "ref.json")
    ref = reference_models()
    assert np.array_equal(ref.mu, np.asarray(d["mu_model"]))
    assert np.array_equal(ref.std, np.asarray(d["std_model"]))
    assert np.array_equal(ref.raw_histograms, np.asarray(d["observation_model"]))
    assert ref.mu.shape == (10, 14) and ref.histograms.shape == (14, 10, 64)
    assert ref.policy_names[0] == "base" and ref.policy_names[-1] == "reactive"
    assert ref.type_names[0] == "distracted_collaborative"
    np.testing.assert_allclose(ref.histograms.sum(-1), 1.0, atol=1e-12)
    # the six short rows of the file: the reactive policy against types 4..9
    assert [(p, t) for p, t, _ in ref.renormalised] == [(13, t) for t in range(4, 10)]
    assert load_reference_json(tmp_path / "ref.json").type_names == ref.type_names


def test_reference_facts_the_targets_rest_on():
    ref = reference_models()
    best = fm.best_policies(ref.mu)
    assert ref.policy_index("reactive") not in set(best.tolist())  # reactive best for no type
    b, r = fm.base_vs_random(ref.mu)
    assert b > r  # 3.77 vs 3.61
    assert 0.35 < fm.type_separation(ref.histograms) < 0.43  # 0.39
    # experts: "detected + grasped successfully" (code 5) in about 2/3 of steps
    assert ref.histograms[:, ref.type_index("expert_nontired_collaborative"), 5].mean() > 0.6


def test_bad_reference_file_is_refused_naming_the_field(tmp_path):
    ref = reference_models()
    d = dict(schema="fabric_jax.fidelity_reference/1", type_names=list(ref.type_names),
             policy_names=list(ref.policy_names), mu_model=ref.mu.tolist(), std_model=ref.std.tolist(),
             observation_model=ref.raw_histograms[:, :, :32].tolist())
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ReferenceError, match="observation_model has shape"):
        load_reference_json(p)
    d["observation_model"] = ref.raw_histograms.tolist()
    d["mu_model"][3][2] = float("nan")
    p.write_text(json.dumps(d).replace("NaN", "NaN"))
    with pytest.raises(ReferenceError, match=r"mu_model\(3, 2\) is not finite"):
        load_reference_json(p)
    with pytest.raises(ReferenceError, match="unknown type"):
        ref.type_index("nobody")


def test_defective_tasks_are_packages_failing_within_seconds_of_their_start():
    out = defective_tasks(["fail", "fail", "human", "robot", "fail"], [2, 31, 2, 0, 9.9])
    assert out.tolist() == [True, False, False, False, True]
    with pytest.raises(ValueError, match="task 1 lasts -3"):
        defective_tasks(["fail", "fail"], [2, -3])


def test_the_reference_runs_broken_segment_shows_in_its_histograms():
    """The shipped defects (counted from the original's logs) are the policy6 cells of its broken run segment, and
    the .mat agrees independently: a wholly defective cell's histogram is "detected + idle" (code 33) only."""
    d, ref = reference_defects(), reference_models()
    assert len(d.tasks) == int(d.defective.sum()) == 130 and int(d.logged.sum()) == 5616
    full = [(d.policy_names[i], d.type_names[j]) for i, j in np.argwhere((d.defective == d.logged) & (d.logged > 0))]
    assert full == [("policy6", "beginner_nontired_collaborative"), ("policy6", "beginner_nontired_noncollaborative")]
    assert all(t[4] < 10 for t in d.tasks) and sum(t[0] == "exp4_3298-3426t.csv" for t in d.tasks) == 129
    for p, t in full:
        assert ref.histograms[ref.policy_index(p), ref.type_index(t), 33] > 0.99
    ok = d.clean_mask()
    assert ok.sum() == 140 - 5 and not ok[d.policy_names.index("policy6"), d.type_names.index("beginner_tired_collaborative")]
    sub = d.clean_mask(["policy6", "base"], ["beginner_nontired_collaborative", "expert_nontired_collaborative"])
    assert sub.tolist() == [[False, True], [True, True]]
    with pytest.raises(ReferenceError, match="unknown policy"):
        d.clean_mask(["nobody"], ["distracted_collaborative"])


def test_bad_defects_file_is_refused_naming_the_field(tmp_path):
    d = reference_defects()
    blob = dict(schema="fabric_jax.fidelity_reference_defects/1", policy_names=list(d.policy_names),
                type_names=list(d.type_names), defective=d.defective.tolist(), logged=d.logged.tolist(),
                tasks=[list(t) for t in d.tasks])
    p = tmp_path / "defects.json"
    blob["defective"][6][6] = 51
    p.write_text(json.dumps(blob))
    with pytest.raises(ReferenceError, match=r"defective\(6, 6\) = 51 outside \[0, logged = 50\]"):
        load_reference_defects(p)
    del blob["logged"]
    p.write_text(json.dumps(blob))
    with pytest.raises(ReferenceError, match="field 'logged' missing"):
        load_reference_defects(p)


def test_simulation_fidelity_reports_the_clean_cells_beside_the_target():
    ref = reference_models()
    h = ref.histograms.copy()
    h[6, 7] = 1 / 64.0  # a held-out cell, marked defective below
    ok = np.ones((14, 10), bool)
    ok[6, 7] = False
    f = fm.simulation_fidelity(h, ref.mu, ref, ref.policy_names, ref.type_names, clean_mask=ok)
    assert f["tv_heldout_clean"] == 0.0 < f["tv_heldout"]
    assert f["targets"]["tv_heldout"]["value"] == f["tv_heldout"]  # the target stays on every held-out cell
    assert f["defective_cells"] == [["policy6", "beginner_nontired_noncollaborative", "held-out"]]


# ----------------------------------------------------------------------------- metrics


def test_code_histograms_count_valid_steps_only():
    codes = np.array([[[5, 5, 33, 63]]])
    mask = np.array([[[True, True, True, False]]])
    h = fm.code_histograms(codes, mask)
    assert h.shape == (1, 1, 64)
    np.testing.assert_allclose(h[0, 0, [5, 33, 63]], [2 / 3, 1 / 3, 0.0])
    with pytest.raises(ValueError, match=r"codes\(0, 0, 3\) = 64 outside"):
        fm.code_histograms(np.array([[[1, 2, 3, 64]]]))
    with pytest.raises(ValueError, match="no valid step for \\(policy=0, type=0\\)"):
        fm.code_histograms(codes, np.zeros_like(mask))


def test_tv_distance_bounds_and_value():
    p = np.eye(4)[0]
    q = np.eye(4)[1]
    assert fm.tv_distance(p, p) == 0.0
    assert fm.tv_distance(p, q) == 1.0
    assert fm.tv_distance(p, np.full(4, 0.25)) == pytest.approx(0.75)


def test_cell_split_halves_every_policy_and_type():
    fit = fm.cell_split(14, 10)
    assert fit.sum() == 70
    assert np.all(fit.sum(0) == 7) and np.all(fit.sum(1) == 5)


def test_type_separation_orders_separable_above_identical():
    rng = np.random.default_rng(0)
    same = np.broadcast_to(rng.dirichlet(np.ones(64)), (3, 4, 64))
    apart = np.zeros((3, 4, 64))
    for t in range(4):
        apart[:, t, t] = 1.0
    assert fm.type_separation(same) == pytest.approx(0.0, abs=1e-12)
    assert fm.type_separation(apart) == pytest.approx(1.0)


def _task_hists(rng, p, n_tasks, steps=4):
    """Per-task normalised histograms of ``steps`` codes drawn from ``p``."""
    return rng.multinomial(steps, p, size=n_tasks) / steps


def test_sampling_floor_estimates_a_reference_samples_distance_to_its_own_distribution():
    rng = np.random.default_rng(0)
    n_cells, n_ref = 40, 50
    ps = rng.dirichlet(np.full(8, 0.7), size=n_cells)
    truth = np.mean([fm.tv_distance(_task_hists(rng, p, n_ref).mean(0), p) for p in ps
                     for _ in range(10)])  # a 50-task cell against its exact distribution
    h = np.concatenate([_task_hists(rng, p, 200) for p in ps])
    cell = np.repeat(np.arange(n_cells), 200)
    fl = fm.sampling_floor(h, np.ones(len(h)), cell, n_ref=n_ref)
    assert fl["cells"] == n_cells and fl["tasks_per_cell"] == 200
    assert abs(fl["floor"] - truth) < 0.12 * truth, (fl, truth)
    # halves of 100 tasks differ by as much as one 50-task sample from its distribution (sqrt(1/100 + 1/100))
    assert fl["split_half"] == pytest.approx(fl["floor"])
    # a reference of 12 tasks is further off its distribution, by about sqrt(50 / 12)
    truth12 = np.mean([fm.tv_distance(_task_hists(rng, p, 12).mean(0), p) for p in ps for _ in range(10)])
    f12 = fm.sampling_floor(h, np.ones(len(h)), cell, n_ref=12)["floor"]
    assert abs(f12 - truth12) < 0.12 * truth12 and f12 > 1.5 * fl["floor"], (f12, truth12)
    # the same tasks summed into runs of 25 (seeds of a study) give the same floor
    runs = h.reshape(n_cells * 8, 25, 8).sum(1)
    fr = fm.sampling_floor(runs, np.full(len(runs), 25.0), np.repeat(np.arange(n_cells), 8), n_ref=n_ref)
    assert abs(fr["floor"] - fl["floor"]) < 0.1 * fl["floor"]
    # a mask keeps only its cells
    mask = np.arange(n_cells) % 2 == 0
    assert fm.sampling_floor(h, np.ones(len(h)), cell, mask=mask, n_ref=n_ref)["cells"] == n_cells // 2


def test_sampling_floor_refuses_bad_units_naming_them():
    h = np.full((4, 3), 1 / 3)
    with pytest.raises(ValueError, match="unit 2"):
        fm.sampling_floor(h, np.array([1.0, 1.0, 0.0, 1.0]), np.zeros(4, int))
    with pytest.raises(ValueError, match="do not agree"):
        fm.sampling_floor(h, np.ones(3), np.zeros(4, int))
    with pytest.raises(ValueError, match="two units"):
        fm.sampling_floor(h, np.ones(4), np.arange(4))


def test_simulation_fidelity_of_the_reference_itself_meets_every_target():
    ref = reference_models()
    f = fm.simulation_fidelity(ref.histograms, ref.mu, ref, ref.policy_names, ref.type_names)
    assert f["tv_heldout"] == 0.0 and f["spearman"] == pytest.approx(1.0)
    assert f["reactive_best_types"] == 0 and f["best_policy_agreement"] == 1.0
    assert all(t["met"] for t in f["targets"].values())


def test_simulation_fidelity_detects_a_worse_world():
    """Uniform code histograms and a ranking that favours reactive fail the targets they should."""
    ref = reference_models()
    h = np.full((14, 10, 64), 1 / 64)
    mu = -ref.mu.copy()
    mu[:, ref.policy_index("reactive")] = 10.0
    f = fm.simulation_fidelity(h, mu, ref, ref.policy_names, ref.type_names)
    t = f["targets"]
    assert not t["tv_heldout"]["met"] and f["tv_heldout"] > 0.5
    assert not t["spearman"]["met"] and f["spearman"] < 0
    assert not t["reactive_best_types"]["met"] and f["reactive_best_types"] == 10
    assert not t["type_separation"]["met"] and f["type_separation"] == 0.0


def test_simulation_fidelity_matches_cells_by_name():
    ref = reference_models()
    pols = ("reactive", "base")
    typs = ("expert_nontired_collaborative", "distracted_collaborative")
    pi = [ref.policy_index(p) for p in pols]
    ti = [ref.type_index(t) for t in typs]
    h = ref.histograms[np.ix_(pi, ti)]
    mu = ref.mu[np.ix_(ti, pi)]
    f = fm.simulation_fidelity(h, mu, ref, pols, typs)
    assert f["tv_all"] == 0.0
    with pytest.raises(ValueError, match="mu has shape"):
        fm.simulation_fidelity(h, mu.T[:1], ref, pols, typs)


# ----------------------------------------------------------------------------- paired short-term tests


def _table(effect=0.2, n_types=4, n_seeds=5, n_tasks=3, seed=0):
    """A short-term table where proactive beats reactive by ``effect`` on contribution, same type/seed noise."""
    rng = np.random.default_rng(seed)
    rows = []
    for t in range(n_types):
        for s in range(n_seeds):
            base = rng.uniform(0.2, 0.6, n_tasks)
            for c, shift in (("proactive", effect), ("reactive", 0.0), ("alone", -0.1)):
                for k in range(n_tasks):
                    noise = rng.normal(0, 0.02)
                    rows.append(dict(controller=c, type_id=t, type=str(t), seed=s, task=k,
                                     task_success=float(base[k] + shift > 0.4), success_rate=base[k] + shift,
                                     human_success_rate=0.9, human_contribution=base[k] + shift + noise,
                                     efficiency=base[k] + shift + noise, warnings={"proactive": 1.0, "reactive": 3.0,
                                                                                   "alone": 0.0}[c],
                                     utility={"proactive": 4.0, "reactive": 1.5, "alone": 0.5}[c] + noise,
                                     duration=10.0, robot_placements=0.0 if c == "alone" else 2.0,
                                     robot_placements_ok=0.0 if c == "alone" else 2.0))
    return pd.DataFrame(rows)


def test_paired_tests_find_a_real_paired_difference_and_not_a_null_one():
    pt = paired_tests(_table(effect=0.2)).set_index("metric")
    c = pt.loc["human_contribution"]
    assert c.n_pairs == 20 and c.mean_diff == pytest.approx(0.2, abs=0.02)
    assert c.wilcoxon_p < 1e-3 and c.ttest_p < 1e-3
    assert c.cohen_dz > 2 and c.rank_biserial == pytest.approx(1.0)
    null = paired_tests(_table(effect=0.0)).set_index("metric").loc["human_contribution"]
    assert null.wilcoxon_p > 0.05 and abs(null.cohen_dz) < 1
    same = paired_tests(_table()).set_index("metric").loc["human_success_rate"]  # identical values
    assert same.wilcoxon_p == 1.0 and same.cohen_dz == 0.0


def test_paired_tests_pair_by_type_and_seed():
    """The per-unit noise is shared by both controllers: pairing removes it, an unpaired view would not."""
    tb = _table(effect=0.05)
    pt = paired_tests(tb).set_index("metric").loc["human_contribution"]
    u = unit_means(tb)
    x = u[u.controller == "proactive"].human_contribution.to_numpy()
    y = u[u.controller == "reactive"].human_contribution.to_numpy()
    import scipy.stats

    assert pt.ttest_p < scipy.stats.ttest_ind(x, y).pvalue / 100


def test_paired_tests_refuse_missing_controllers_and_columns():
    tb = _table()
    with pytest.raises(ValueError, match="no rows for controller 'robot'"):
        paired_tests(tb, "robot", "alone")
    with pytest.raises(ValueError, match="lacks columns"):
        paired_tests(tb.drop(columns=["warnings"]))


def test_user_study_targets_met_and_not_met():
    t = user_study_targets(_table(effect=0.2))
    assert t["contribution_proactive_gt_reactive"]["met"]
    assert t["warnings_reactive_ge_2.5x_proactive"]["met"] and t["warnings_reactive_ge_2.5x_proactive"]["value"] == 3.0
    assert t["reward_proactive_ge_2x_reactive"]["met"]
    assert t["reward_proactive_ge_2x_reactive"]["value"] == pytest.approx(4.0 - 2 * 1.5, abs=0.02)
    assert t["takeovers_ge_95pct_ok"]["met"] and t["takeovers_ge_95pct_ok"]["value"] == 1.0
    tb = _table(effect=0.2)
    tb.loc[tb.controller == "proactive", "warnings"] = 2.0
    tb.loc[tb.controller == "reactive", "robot_placements_ok"] = 1.0
    t2 = user_study_targets(tb)
    assert not t2["warnings_reactive_ge_2.5x_proactive"]["met"]
    assert not t2["takeovers_ge_95pct_ok"]["met"] and t2["takeovers_ge_95pct_ok"]["value"] == pytest.approx(0.75)
    n = user_study_targets(_table(effect=0.0))
    assert not n["contribution_proactive_gt_reactive"]["met"]


def test_stack_controllers_kinds():
    lib = controller_library((ctl.APOMDP,))
    one = type(lib)(**{f: getattr(lib, f) for f in ("kind", "model", "policy", "reactive_time_limit",
                                                          "reactive_rules")})
    import jax

    single = jax.tree_util.tree_map(lambda x: x[0], one)
    st = stack_controllers(single)
    assert np.asarray(st.kind).tolist() == [ctl.APOMDP, ctl.REACTIVE, ctl.NONE]
    with pytest.raises(ValueError, match="must be an A-POMDP"):
        stack_controllers(jax.tree_util.tree_map(lambda x: x[1], stack_controllers(single)))
    assert math.isfinite(float(np.asarray(st.reactive_time_limit)[1]))


def test_grid_stats_reduce_a_policy_major_grid():
    from types import SimpleNamespace

    from fabric_jax.fidelity.measure import grid_stats

    # 2 policies x 1 type x 2 seeds = 4 pairs, 1 task of 3 steps each; the first step of a task is not recorded
    # and every task weighs alike (the original's observation model)
    code = np.array([[[5, 33, 33]], [[5, 5, 0]], [[33, 33, 0]], [[33, 0, 0]]])
    valid = np.array([[[True, True, True]], [[True, True, False]], [[True, True, True]], [[True, True, False]]])
    ra = np.array([[[ctl.GRASP, 0, 0]], [[0, 0, 0]], [[ctl.GRASP, ctl.GRASP, 0]], [[0, 0, 0]]])
    steps = SimpleNamespace(code6=code, valid=valid, robot_action=ra)
    tasks = SimpleNamespace(utility=np.array([[1.0], [3.0], [-1.0], [-3.0]]), task_success=np.array([[1], [1], [0], [0]]),
                            n_steps=np.array([[3], [2], [3], [2]]), human_success_rate=np.ones((4, 1)))
    g = grid_stats(steps, tasks, n_policies=2, n_types=1, n_seeds=2)
    np.testing.assert_allclose(g.hist[0, 0, [5, 33]], [0.5, 0.5])  # step-weighted it would be 1/3, 2/3
    np.testing.assert_allclose(g.hist[1, 0, [33, 0]], [0.25, 0.75])
    assert g.mu.shape == (1, 2) and g.mu[0, 0] == 2.0 and g.mu[0, 1] == -2.0
    np.testing.assert_allclose(g.grasp_rate[:, 0], [0.2, 0.4])
    np.testing.assert_allclose(g.success[:, 0], [1.0, 0.0])


def test_task_code_histograms_weigh_tasks_alike_and_skip_the_first_step():
    codes = np.array([[[[1, 5, 5, 5], [1, 33, 0, 0]]]])  # one cell, two tasks
    mask = np.array([[[[True, True, True, True], [True, True, False, False]]]])
    h = fm.task_code_histograms(codes, mask)
    np.testing.assert_allclose(h[0, 0, [1, 5, 33]], [0.0, 0.5, 0.5])
    np.testing.assert_allclose(fm.task_code_histograms(codes, mask, recorded_from=0)[0, 0, [1, 5, 33]],
                               [0.375, 0.375, 0.25])
    with pytest.raises(ValueError, match="no recorded step"):
        fm.task_code_histograms(codes, mask & (np.arange(4) < 1))
    with pytest.raises(ValueError, match="n_tasks, n_steps"):
        fm.task_code_histograms(codes[0])


def test_shipped_calibration_loads_with_its_setting_specific_fields():
    from fabric_jax import fidelity
    from fabric_jax.sim.params import default_env_params

    assert fidelity.has_calibration(), "the package ships fabric_jax/fidelity/data/calibrated_env_params.json"
    d = json.loads(fidelity.calibrated_file().read_text())
    assert d["schema"] == "fabric_jax.sim.env_params/1" and d["meta"]["fit"].startswith("python -m pipelines.calibrate")
    base = default_env_params().replace(event_wait_time=np.float32(30.0))
    shared = fidelity.calibrated_env_params(base)
    sim = fidelity.calibrated_env_params(base, setting="simulation_study")
    assert float(shared.event.wait_time) == 30.0  # the user study keeps its belt
    own = d["settings"]["simulation_study"]
    assert float(sim.event.wait_time) == pytest.approx(own["event"]["wait_time"])
    # the simulation study's own fields over the shared ones, which the user study keeps
    np.testing.assert_allclose(np.asarray(sim.p_miss), own.get("p_miss", d["params"]["p_miss"]), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(shared.p_miss), d["params"]["p_miss"], rtol=1e-6)


def test_cell_arrays_with_task_histograms_weigh_tasks_not_steps():
    from fabric_jax.fidelity.calibration import cell_arrays

    counts = np.zeros((1, 2, 64))
    counts[0, 0, 5], counts[0, 1, 33] = 9, 1  # pair 0: 9 steps in 3 tasks; pair 1: 1 step in 1 task
    th = np.zeros((1, 2, 64))
    th[0, 0, 5], th[0, 1, 33] = 3.0, 1.0  # sums of per-task normalised histograms
    nt = np.array([[3, 1]])
    util = np.zeros((1, 2, 3))
    pid, tid = np.array([0, 0]), np.array([0, 0])
    h_step, _ = cell_arrays(counts, util, pid, tid, 1, 1)
    h_task, _ = cell_arrays(counts, util, pid, tid, 1, 1, task_hist=th, n_hist_tasks=nt)
    np.testing.assert_allclose(h_step[0, 0, 0, [5, 33]], [0.9, 0.1])
    np.testing.assert_allclose(h_task[0, 0, 0, [5, 33]], [0.75, 0.25])
    with pytest.raises(ValueError, match="go together"):
        cell_arrays(counts, util, pid, tid, 1, 1, task_hist=th)


def test_the_recorder_weighs_each_tasks_histogram_with_and_without_its_first_step():
    from types import SimpleNamespace

    from fabric_jax.fidelity.calibration import recorded_task_hists, summary_cells

    th, th0 = np.zeros((1, 2, 64)), np.zeros((1, 2, 64))
    th[0, :, 5] = 1.0  # one task per pair, from its second step: all "grasped"
    th0[0, :, 5], th0[0, :, 33] = 0.5, 0.5  # with its first step ("detected + idle")
    s = SimpleNamespace(code6_counts=np.ones((1, 2, 64)), utility=np.zeros((1, 2, 1)), policy_id=np.array([0, 1]),
                        type_id=np.array([0, 0]), code6_task_hist=th, n_recorded_tasks=np.array([[1, 1]]),
                        code6_task_hist0=th0, n_recorded_tasks0=np.array([[1, 1]]))
    h, n = recorded_task_hists(s, np.array([0.0, 0.5]))
    np.testing.assert_allclose(h[0, 0, [5, 33]], [1.0, 0.0])  # never recorded: as before
    np.testing.assert_allclose(h[0, 1, [5, 33]], [0.75, 0.25])
    np.testing.assert_allclose(n, [[1.0, 1.0]])
    hist, _ = summary_cells(s, 2, 1, first_rate=np.array([1.0, 0.0]))
    np.testing.assert_allclose(hist[0, :, 0, 33], [0.5, 0.0])
    with pytest.raises(ValueError, match="first_rate must be in"):
        recorded_task_hists(s, np.array([0.0, 1.5]))


def test_the_recorders_first_step_rates_pool_the_fit_half_by_controller_kind():
    from fabric_jax.fidelity.calibration import first_step_rates
    from fabric_jax.fidelity.metrics import cell_split
    from fabric_jax.fidelity.reference import reference_recorder
    from fabric_jax.sim import controllers as ctl
    from fabric_jax.sim.study import SIM_POLICIES, SIM_TYPES

    rec = reference_recorder()
    assert (rec.policy_names, rec.type_names) == (SIM_POLICIES, SIM_TYPES)
    kinds = np.array([ctl.REACTIVE if p == "reactive" else ctl.APOMDP for p in SIM_POLICIES])
    q = first_step_rates(SIM_POLICIES, kinds)
    # by hand: the fit half's clean cells of each kind, pooled
    use = cell_split(14, 10) & reference_defects().clean_mask(SIM_POLICIES, SIM_TYPES)
    for k in (ctl.APOMDP, ctl.REACTIVE):
        m = (kinds == k)[:, None] & use
        assert q[kinds == k] == pytest.approx(rec.first_recorded[m].sum() / rec.tasks[m].sum())
    # the reactive robot's first steps were recorded far more often than the A-POMDPs' (0.42 vs 0.12)
    assert q[kinds == ctl.REACTIVE][0] > 3 * q[kinds == ctl.APOMDP][0] > 0.3
    # held-out cells lend nothing: changing one moves no rate
    other = type(rec)(tasks=rec.tasks, first_recorded=rec.first_recorded.copy(), policy_names=rec.policy_names,
                      type_names=rec.type_names, rule="", source="")
    held = np.argwhere(~use)[0]
    other.first_recorded[tuple(held)] = 0
    np.testing.assert_allclose(other.first_step_rates(SIM_POLICIES, kinds, use), q)
    with pytest.raises(ValueError, match="no logged task of controller kind"):
        rec.first_step_rates(SIM_POLICIES, kinds, use & (kinds != ctl.REACTIVE)[:, None])
    with pytest.raises(ValueError, match="not policies of the simulation study"):
        first_step_rates(["base", "candidate7"], kinds[:2])


def test_bad_recorder_file_is_refused_naming_the_field(tmp_path):
    from fabric_jax.fidelity.reference import load_reference_recorder, reference_recorder

    r = reference_recorder()
    blob = dict(schema="fabric_jax.fidelity_reference_recorder/1", policy_names=list(r.policy_names),
                type_names=list(r.type_names), tasks=r.tasks.tolist(), first_recorded=r.first_recorded.tolist())
    p = tmp_path / "recorder.json"
    blob["first_recorded"][0][0] = blob["tasks"][0][0] + 1
    p.write_text(json.dumps(blob))
    with pytest.raises(ReferenceError, match=r"first_recorded\(0, 0\) = \d+ outside \[0, tasks = \d+\]"):
        load_reference_recorder(p)
    blob["first_recorded"] = blob["first_recorded"][:3]
    p.write_text(json.dumps(blob))
    with pytest.raises(ReferenceError, match="first_recorded \\(3, 10\\) / tasks \\(14, 10\\)"):
        load_reference_recorder(p)
    del blob["tasks"]
    p.write_text(json.dumps(blob))
    with pytest.raises(ReferenceError, match="field 'tasks' missing"):
        load_reference_recorder(p)


def test_shipped_calibration_was_fitted_for_the_simulation_study_humans():
    """A calibration fitted for other humans (action model) is stale: re-fit it (python -m pipelines.calibrate
    calibrate.write_package=true) when ``sim.study.simulation_human_config`` changes."""
    from fabric_jax import fidelity
    from fabric_jax.sim import study as st

    meta = json.loads(fidelity.calibrated_file().read_text())["meta"]
    h = st.simulation_human_config()
    assert "humans" in meta, "the shipped calibration does not say which humans it was fitted for"
    got = meta["humans"]
    assert (float(got["temperature"]), float(got["epsilon"]), int(got["horizon"]), got["leaf"],
            float(got.get("belief_weight", 0.0))) == (h.temperature, h.epsilon, h.horizon, h.leaf, h.belief_weight), \
        (got, h)
    # and for the study's world tables (a calibration from before the flag was fitted with it off)
    assert bool(got.get("sampler_min_without_taskrobot", False)) == h.rules.sampler_min_without_taskrobot, (got, h)
    # and for the sensing rules the study's codes follow (a calibration from before them had none)
    assert tuple(got.get("sensing_rules", ())) == st.sensing_rules_of(h.rules), (got, h)
    # and for the take-over rule and the humans' action source (planned, or the logged actions' prior weight)
    assert bool(got.get("takeover_ends_on_human_success", False)) == h.rules.takeover_ends_on_human_success, got
    assert got.get("action_prior") == h.action_prior, (got, h)
    # and for the study's reactive robot and the original's recorder (calibrations before them had neither)
    from pipelines.calibrate import RECORDER_META

    assert meta.get("reactive") == st.SIM_REACTIVE, meta.get("reactive")
    assert meta.get("recorder") == RECORDER_META, meta.get("recorder")
    # the start is recorded without this machine's checkout path (pipelines.calibrate.start_record)
    assert not str(meta.get("start", "")).startswith("/"), meta.get("start")
    # the fit never ships a setting worse than its start on the re-measured fit loss, unless it meets the ranking
    # targets the start misses (pipelines.calibrate.choose_final)
    import pandas as pd

    from pipelines.calibrate import meets_ranking_targets

    shipped = meta["base_final"] if meta.get("chosen") == "base" else meta["best_final"]
    ok = meets_ranking_targets(pd.DataFrame([shipped, meta["base_final"]]))
    assert shipped["loss"] <= meta["base_final"]["loss"] or (ok[0] and not ok[1])


def test_calibrate_humans_overrides_the_study_humans_and_refuses_unknown_keys():
    """calibrate.humans: the humans a calibration is fitted for (sim.study.simulation_human_config's arguments),
    recorded in the meta; an unknown key is refused by name."""
    from omegaconf import OmegaConf

    from fabric_jax.sim import study as st
    from pipelines.calibrate import _humans_meta, fit_humans
    from pipelines.fidelity_conf import CalibrateConf, FidelityConf, check

    c = OmegaConf.structured(CalibrateConf(humans=dict(belief_weight=0.3, action_prior=None,
                                                        sampler_min_without_taskrobot=True)))
    h = fit_humans(c)
    assert h == st.simulation_human_config(belief_weight=0.3, action_prior=None, sampler_min_without_taskrobot=True)
    off = fit_humans(OmegaConf.structured(CalibrateConf(humans=dict(sampler_min_without_taskrobot=False))))
    assert h.rules.sampler_min_without_taskrobot and not off.rules.sampler_min_without_taskrobot
    meta = _humans_meta(c)
    assert meta["belief_weight"] == 0.3 and meta["sampler_min_without_taskrobot"] is True
    assert meta["action_prior"] is None and _humans_meta(OmegaConf.structured(CalibrateConf()))["action_prior"] == 2.0
    assert fit_humans(OmegaConf.structured(CalibrateConf())) == st.simulation_human_config()
    r1 = fit_humans(OmegaConf.structured(CalibrateConf(humans=dict(sensing_rules=["R1"]))))
    assert r1 == st.simulation_human_config(sensing_rules=("R1",)) and _humans_meta(
        OmegaConf.structured(CalibrateConf(humans=dict(sensing_rules=["R1"]))))["sensing_rules"] == ["R1"]
    with pytest.raises(ValueError, match="sensing_rules.*R9"):
        fit_humans(OmegaConf.structured(CalibrateConf(humans=dict(sensing_rules=["R9"]))))
    bad = OmegaConf.create(dict(calibrate=OmegaConf.structured(CalibrateConf(humans=dict(tempreature=1.0))),
                                fidelity=OmegaConf.structured(FidelityConf())))
    assert any("calibrate.humans.tempreature" in p for p in check(bad))


def test_calibrate_records_its_start_file_relative_to_the_repository(tmp_path):
    from pathlib import Path

    from pipelines.calibrate import start_record

    root = Path(__file__).resolve().parents[1]
    assert start_record("default") == "default" and start_record("calibrated") == "calibrated"
    assert start_record(root / "benchmarks" / "results" / "x.json") == "benchmarks/results/x.json"
    assert start_record(tmp_path / "y.json") == "y.json"


def test_calibrate_can_start_from_a_calibration_file():
    """calibrate.start=<file>: the search starts from that calibration (its shared and simulation-study fields),
    read as the shipped one is; a missing file is refused by name."""
    import jax
    from omegaconf import OmegaConf

    from fabric_jax import fidelity
    from fabric_jax.sim import study as st
    from pipelines.calibrate import base_params
    from pipelines.fidelity_conf import CalibrateConf, FidelityConf, check

    if not fidelity.has_calibration():
        pytest.skip("the package ships no calibration")
    sc = st.simulation_scenario(n_tasks=1)

    def cfg(start):
        return OmegaConf.create(dict(calibrate=OmegaConf.structured(CalibrateConf(start=start)),
                                     fidelity=OmegaConf.structured(FidelityConf())))

    a = base_params(cfg("calibrated"), sc)
    b = base_params(cfg(str(fidelity.calibrated_file())), sc)
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
    assert not check(cfg(str(fidelity.calibrated_file())))
    assert any("calibrate.start='/nonexistent.json'" in p for p in check(cfg("/nonexistent.json")))


def test_the_study_summary_keeps_each_tasks_histogram_with_its_first_step_too():
    from types import SimpleNamespace

    import jax.numpy as jnp

    from fabric_jax.sim.study import summarise

    valid = jnp.array([[[True, True, True], [True, False, False]]])  # one pair, two tasks
    code6 = jnp.array([[[33, 5, 5], [33, 0, 0]]])
    steps = SimpleNamespace(valid=valid, code6=code6, robot_action=jnp.zeros_like(code6))
    z = jnp.zeros((1, 2))
    tasks = SimpleNamespace(utility=z, task_success=z, warnings=z, human_contribution=z, efficiency=z, success_rate=z)
    s = summarise(steps, tasks)
    np.testing.assert_allclose(np.asarray(s["code6_task_hist"])[0, [5, 33]], [1.0, 0.0])  # task 2 has no 2nd step
    assert int(s["n_recorded_tasks"][0]) == 1
    np.testing.assert_allclose(np.asarray(s["code6_task_hist0"])[0, [5, 33]], [2 / 3, 1 + 1 / 3])
    assert int(s["n_recorded_tasks0"][0]) == 2
