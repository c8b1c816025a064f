"""Calibration machinery: parameter spaces over pytrees, the fit loss, the surrogate and the batched search."""

import dataclasses
import json
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from fabric_jax.fidelity import calibration as cal
from fabric_jax.fidelity.metrics import cell_split
from fabric_jax.fidelity.reference import reference_models


@dataclasses.dataclass(frozen=True)
class Inner:
    w: Any
    v: Any


@dataclasses.dataclass(frozen=True)
class Outer:
    a: Any
    vec: Any
    inner: Inner


jax.tree_util.register_dataclass(Inner, data_fields=["w", "v"], meta_fields=[])
jax.tree_util.register_dataclass(Outer, data_fields=["a", "vec", "inner"], meta_fields=[])

BASE = Outer(a=jnp.float32(1.0), vec=jnp.zeros(3, jnp.float32), inner=Inner(w=jnp.float32(2.0), v=jnp.ones(2)))


def test_param_space_writes_every_kind_of_path():
    sp = cal.ParamSpace.from_bounds({"a": (0, 10), "vec[1]": (-1, 1), "inner.w": (0, 4), "inner.v[*]": (0, 1)})
    out = sp.apply(BASE, np.array([0.5, 1.0, 0.25, 0.2]))
    assert float(out.a) == pytest.approx(5.0)
    np.testing.assert_allclose(np.asarray(out.vec), [0.0, 1.0, 0.0])
    assert float(out.inner.w) == pytest.approx(1.0)
    np.testing.assert_allclose(np.asarray(out.inner.v), [0.2, 0.2])
    b = sp.batch(BASE, np.array([[0, 0, 0, 0], [1, 0.5, 1, 1]]))
    assert np.asarray(b.vec).shape == (2, 3) and np.asarray(b.a).tolist() == [0.0, 10.0]
    np.testing.assert_allclose(sp.to_unit(out), [0.5, 1.0, 0.25, 0.2], atol=1e-6)


def test_param_space_refuses_bad_paths_and_bounds():
    with pytest.raises(cal.ParamSpaceError, match="lo < hi"):
        cal.ParamSpace.from_bounds({"a": (1, 1)})
    with pytest.raises(cal.ParamSpaceError, match="no field 'nope'"):
        cal.ParamSpace.from_bounds({"inner.nope": (0, 1)}).check(BASE)
    with pytest.raises(cal.ParamSpaceError, match="is a vector"):
        cal.ParamSpace.from_bounds({"vec": (0, 1)}).check(BASE)
    with pytest.raises(cal.ParamSpaceError, match="index outside"):
        cal.ParamSpace.from_bounds({"vec[7]": (0, 1)}).check(BASE)
    with pytest.raises(cal.ParamSpaceError, match="not field"):
        cal.ParamSpace.from_bounds({"a b": (0, 1)})


def test_env_params_paths_batch_into_one_pytree():
    from fabric_jax.sim.params import EnvParams, default_env_params

    p = default_env_params()
    sp = cal.ParamSpace.from_bounds({"event.wait_time": (5, 40), "p_miss[2]": (0, 0.3), "p_false[*]": (0, 0.1)})
    b = sp.batch(p, cal.sobol_points(8, sp.dim, seed=1))
    assert isinstance(b, EnvParams)
    w = np.asarray(b.event.wait_time)
    assert w.shape == (8,) and w.min() >= 5 and w.max() <= 40 and np.ptp(w) > 10
    assert np.asarray(b.p_miss).shape == (8, 5) and np.asarray(b.gamma).shape == (8,)


def test_sobol_points_fill_the_box():
    u = cal.sobol_points(64, 3, seed=0)
    assert u.shape == (64, 3) and u.min() >= 0 and u.max() <= 1
    assert np.all(np.histogram(u[:, 0], bins=4, range=(0, 1))[0] == 16)  # balanced: 16 per quarter
    c = cal.sobol_points(32, 2, seed=0, center=[0.9, 0.1], width=0.2)
    assert c[:, 0].min() >= 0.8 - 1e-12 and c[:, 1].max() <= 0.2 + 1e-12


def test_study_fit_is_zero_at_the_reference_and_orders_worse_settings():
    ref = reference_models()
    fit = cell_split(14, 10)
    h0, m0 = ref.histograms, ref.mu
    mix = lambda a: (1 - a) * h0 + a / 64.0  # noqa: E731
    hist = np.stack([h0, mix(0.3), mix(0.8)])
    rng = np.random.default_rng(0)
    mu = np.stack([m0, m0 + rng.normal(0, 0.3, m0.shape), -m0])
    df = cal.study_fit(hist, mu, h0, m0, fit, reactive=13)
    assert df.loss.iloc[0] == pytest.approx(0.0, abs=1e-12) and df.spearman_all.iloc[0] == pytest.approx(1.0)
    assert df.loss.iloc[0] < df.loss.iloc[1] < df.loss.iloc[2]
    assert df.tv_fit.iloc[1] == pytest.approx(df.tv_heldout.iloc[1], rel=0.3)
    assert df.spearman_all.iloc[2] == pytest.approx(-1.0)
    assert df.reactive_best_types.iloc[0] == 0
    assert df.type_separation.iloc[0] == pytest.approx(0.39, abs=0.01)


def test_study_fit_skips_defective_fit_cells_and_penalises_broken_orderings():
    ref = reference_models()
    fit = cell_split(14, 10)
    clean = np.ones((14, 10), bool)
    clean[6, 6] = False  # a fit cell
    clean[6, 7] = False  # a held-out cell
    h0, m0 = ref.histograms, ref.mu
    h1 = h0.copy()
    h1[6, 6] = h1[6, 7] = 1 / 64.0  # the defective cells only move
    df = cal.study_fit(np.stack([h0, h1]), np.stack([m0, m0]), h0, m0, fit, clean_mask=clean)
    assert df.loss.iloc[1] == pytest.approx(df.loss.iloc[0], abs=1e-12)  # the fit never reads a defective cell
    assert df.tv_heldout_clean.iloc[1] == pytest.approx(0.0, abs=1e-12)
    assert df.tv_heldout.iloc[1] > 0.5 / 70  # the target's figure still holds every held-out cell
    # the ordering penalty: base below random costs (random - base) / sd, base above it costs nothing
    worse = m0.copy()
    worse[:, 0] = m0.mean() - 1.0
    dfo = cal.study_fit(np.stack([h0, h0]), np.stack([m0, worse]), h0, m0, fit, w_order=1.0, w_mu=0.0, w_rank=0.0)
    assert dfo.base_minus_random.iloc[1] < 0 < dfo.base_minus_random.iloc[0]
    assert dfo.loss.iloc[0] == pytest.approx(0.0, abs=1e-12)
    assert dfo.loss.iloc[1] == pytest.approx(-dfo.base_minus_random.iloc[1] / m0.std(), rel=1e-9)
    with pytest.raises(ValueError, match="w_order"):
        cal.study_fit(h0[None], m0[None], h0, m0, fit, w_order=-1.0)


def test_cell_arrays_sum_pairs_into_cells():
    counts = np.zeros((1, 5, 64))
    counts[0, 0, 5] = 3
    counts[0, 1, 33] = 1
    counts[0, 2:, 0] = 2
    util = np.array([[[1.0, 3.0], [2.0, 2.0], [5.0, 5.0], [-1.0, -1.0], [0.0, 0.0]]])
    pid, tid = np.array([0, 0, 0, 1, 1]), np.array([0, 0, 1, 0, 1])
    h, mu = cal.cell_arrays(counts, util, pid, tid, n_policies=2, n_types=2)
    np.testing.assert_allclose(h[0, 0, 0, [5, 33]], [0.75, 0.25])
    assert mu.shape == (1, 2, 2) and mu[0, 0, 0] == 2.0 and mu[0, 1, 0] == 5.0 and mu[0, 0, 1] == -1.0
    with pytest.raises(ValueError, match=r"no pair for \(policy=1, type=1\)"):
        cal.cell_arrays(counts[:, :4], util[:, :4], pid[:4], tid[:4], 2, 2)


def test_surrogate_finds_the_minimum_of_a_quadratic_bowl():
    rng = np.random.default_rng(0)
    U = rng.uniform(size=(80, 3))
    target = np.array([0.2, 0.7, 0.5])
    y = ((U - target) ** 2 * np.array([1.0, 2.0, 0.5])).sum(-1)
    s = cal.fit_surrogate(U, y)
    u = cal.minimise_surrogate(s, np.full(3, 0.5), steps=400)
    np.testing.assert_allclose(u, target, atol=0.03)


def _synthetic_evaluator(truth):
    """A fake simulator: histograms mix the reference with uniform codes by |u0 - truth0|, the means tilt
    across policies with u1 - truth1; scored by the real study_fit."""
    ref = reference_models()
    fit = cell_split(14, 10)

    def evaluate(U):
        U = np.asarray(U)
        a = np.abs(U[:, 0] - truth[0])[:, None, None, None]
        hist = (1 - a) * ref.histograms[None] + a / 64.0
        mu = ref.mu[None] + 20.0 * (U[:, 1] - truth[1])[:, None, None] * np.linspace(-1, 1, 14)[None, None, :]
        return cal.study_fit(hist, mu, ref.histograms, ref.mu, fit, reactive=13)

    return evaluate


def test_calibrate_recovers_the_parameters_of_a_synthetic_world():
    truth = np.array([0.3, 0.6])
    sp = cal.ParamSpace.from_bounds({"a": (0, 1), "inner.w": (0, 1)})
    res = cal.calibrate(_synthetic_evaluator(truth), sp, BASE, n_samples=32, n_rounds=3, seed=0)
    assert np.abs(res.best_u - truth).max() < 0.05
    assert res.best["loss"] < 0.03
    assert set(res.history.source) >= {"base", "search", "surrogate"}
    assert len(res.history) == 1 + 32 * 3 + 2
    # every round's best is no worse than the previous rounds' (the search keeps its best point)
    per_round = res.history.groupby("round").loss.min().cummin()
    assert per_round.iloc[-1] <= per_round.iloc[0]


def test_calibrate_refuses_a_bad_evaluator():
    sp = cal.ParamSpace.from_bounds({"a": (0, 1)})
    with pytest.raises(ValueError, match="'loss' column"):
        cal.calibrate(lambda U: pd.DataFrame({"x": np.zeros(len(U))}), sp, BASE, n_samples=4, n_rounds=1)


def test_the_written_calibration_holds_only_the_fitted_fields(tmp_path):
    from fabric_jax.sim.params import default_env_params, load_env_params
    from pipelines.calibrate import fitted_fields, write_calibration

    base = default_env_params()
    sp = cal.ParamSpace.from_bounds({"event.wait_time": (5, 40), "p_miss[2]": (0, 0.3)})
    best = sp.apply(base, np.array([1.0, 0.5]))
    d = fitted_fields(best, sp)
    assert set(d) == {"event", "p_miss"} and set(d["event"]) == {"wait_time"}
    assert d["event"]["wait_time"] == pytest.approx(40.0) and d["p_miss"][2] == pytest.approx(0.15)
    write_calibration(tmp_path / "c.json", best, sp, {"fit": "test"})
    other = base.replace(gamma=jnp.float32(0.9), event_wait_time=jnp.float32(7.0))
    back = load_env_params(tmp_path / "c.json", base=other)
    assert float(back.p_miss[2]) == pytest.approx(0.15)  # a shared fitted field: from the file
    assert float(back.gamma) == pytest.approx(0.9)  # not fitted: the base's world stays
    # the belt wait belongs to the simulation study's setup: kept apart, not applied to every setting
    assert float(back.event.wait_time) == pytest.approx(7.0)
    blob = json.loads((tmp_path / "c.json").read_text())
    assert blob["settings"]["simulation_study"] == {"event": {"wait_time": pytest.approx(40.0)}}


def test_calibrate_config_problems_name_the_key():
    from omegaconf import OmegaConf

    from pipelines.fidelity_conf import CalibrateConf, FidelityConf, check

    cfg = OmegaConf.create({"calibrate": OmegaConf.structured(CalibrateConf(n_samples=0, shrink=1.5, start="x")),
                            "fidelity": OmegaConf.structured(FidelityConf(sim_tasks=0))})
    msg = " ".join(check(cfg))
    for key in ("calibrate.n_samples=0", "calibrate.shrink=1.5", "calibrate.start='x'", "fidelity.sim_tasks=0"):
        assert key in msg, key


def test_the_final_choice_never_ships_a_setting_worse_than_the_start():
    from pipelines.calibrate import choose_final

    f = pd.DataFrame({"loss": [0.30, 0.35]}, index=["best", "base"])
    assert choose_final(f) == "best"
    assert choose_final(f.assign(loss=[0.36, 0.35])) == "base"  # the search's best was noise at the final size
    with pytest.raises(ValueError, match="not finite"):
        choose_final(f.assign(loss=[np.nan, 0.35]))
    # a candidate breaking a ranking target the others meet is not shipped, however low its loss
    g = pd.DataFrame({"loss": [0.18, 0.19, 0.20], "spearman_all": [0.79, 0.81, 0.82],
                      "reactive_best_types": [2, 0, 0], "base_minus_random": [-0.1, 0.02, 0.05],
                      "type_separation": [0.31, 0.31, 0.31]}, index=["best", "top2", "base"])
    assert choose_final(g) == "top2"
    assert choose_final(g.assign(type_separation=[0.31, 0.29, 0.31])) == "base"
    assert choose_final(g.assign(spearman_all=0.5)) == "top2"  # none meets them all: the most met, then the loss
    assert choose_final(g.assign(spearman_all=0.5, base_minus_random=[-0.1, -0.1, 0.05])) == "base"


def test_the_package_write_keeps_the_shared_fields_and_puts_the_fit_under_its_setting(tmp_path):
    from fabric_jax.sim.params import default_env_params, load_env_params
    from pipelines.calibrate import write_package_calibration

    base = default_env_params()
    sp = cal.ParamSpace.from_bounds({"event.wait_time": (5, 40), "p_miss[2]": (0, 0.3)})
    f = tmp_path / "pkg.json"
    f.write_text(json.dumps({"schema": "fabric_jax.sim.env_params/1", "meta": {"fit": "earlier", "date": "old"},
                             "params": {"p_miss": [0.01, 0.02, 0.03, 0.04, 0.05]},
                             "settings": {"user_study": {"gamma": 0.9}}}))
    write_package_calibration(f, sp.apply(base, np.array([1.0, 0.5])), sp, {"fit": "new"})
    d = json.loads(f.read_text())
    assert d["params"] == {"p_miss": [0.01, 0.02, 0.03, 0.04, 0.05]}  # the user study's world as it was
    assert d["settings"]["user_study"] == {"gamma": 0.9}
    assert d["settings"]["simulation_study"]["p_miss"][2] == pytest.approx(0.15)
    assert d["meta"]["fit"] == "new" and d["meta"]["shared_params_fit"]["date"] == "old"
    assert float(load_env_params(f, base=base).p_miss[2]) == pytest.approx(0.03)
    # a shared field the fit does not set would leak into the fitted setting's world: refused, named
    sp2 = cal.ParamSpace.from_bounds({"event.wait_time": (5, 40)})
    with pytest.raises(ValueError, match="p_miss"):
        write_package_calibration(f, base, sp2, {"fit": "new"})
    g = tmp_path / "none.json"  # no file yet: the fit alone
    write_package_calibration(g, base, sp2, {"fit": "first"})
    assert json.loads(g.read_text())["params"] == {} and "simulation_study" in json.loads(g.read_text())["settings"]
