"""The ``fit`` pipeline stage on tiny synthetic step tables (no other stage needed)."""

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from hydra import compose, initialize_config_dir
from pathlib import Path

from fabric_jax.learning.synthetic import sample_sequences
from fabric_jax.models.io import load_model
from fabric_jax.models.library import base_apomdp
from fabric_jax.models.pomdp import validate

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def _cfg(overrides):
    from pipelines import config  # noqa: F401  (registers the schemas)

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=overrides)


def _run(cfg, run_dir):
    from pipelines import app, engine, fit

    app.load_stages()
    fit.register(cfg)
    assert engine.stages()["fit"].upstream == ()  # inputs given: no upstream stage runs
    return engine.run_stage("fit", cfg, run_dir)


@pytest.fixture(scope="module")
def labelled_table(tmp_path_factory):
    base = base_apomdp("user_study")
    seqs = sample_sequences(jax.random.key(0), base, 40, 12)
    rows = []
    for i in range(seqs.n):
        for t in range(seqs.length):
            rows.append(dict(sequence=i, step=t, action=base.actions[seqs.actions[i, t]],
                             observation=int(seqs.obs[i, t]), state=base.states[seqs.states[i, t + 1]],
                             state_before=base.states[seqs.states[i, 0]] if t == 0 else None))
    path = tmp_path_factory.mktemp("data") / "lab.csv"
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


def test_supervised_stage_writes_a_valid_model_and_report(labelled_table, tmp_path):
    cfg = _cfg([f"fit.inputs=[{labelled_table}]", "fit.method=supervised", "fit.fit_types=false",
                "fit.prior_strength=5"])
    _run(cfg, tmp_path)
    out = tmp_path / "fit"
    model = load_model(out / "model.pomdpx")
    base = base_apomdp("user_study")
    assert validate(model) == []
    assert model.T.shape == base.T.shape and not np.allclose(model.T, base.T)
    assert np.all(model.T[np.asarray(base.T) == 0] == 0), "the fit keeps the base model's zero structure"
    assert (out / "model.json").exists()
    rep = pd.read_parquet(out / "fit_report.parquet")
    assert len(rep) == 2 * base.n_actions * base.n_states
    assert np.all(rep.ess >= 5.0) and rep["count"].sum() == 2 * 40 * 12
    assert rep.loglik_after.iloc[0] >= rep.loglik_before.iloc[0]
    # model.fitted lets the library stage start from it
    from pipelines.common import base_model

    again = base_model(_cfg([f"model.fitted={out / 'model.pomdpx'}"]))
    np.testing.assert_allclose(again.T, model.T, atol=1e-6)


def test_em_stage_fits_model_and_human_type_from_codes(tmp_path):
    from fabric_jax.humans import likelihood as L
    from fabric_jax.humans import model as M
    from fabric_jax.models.observations import code_to_class
    from pipelines import common

    cfg = _cfg([f"fit.inputs=[{tmp_path / 'robot.parquet'}]", "fit.method=em", "fit.em_iterations=5",
                "fit.fit_types=true", "fit.type_grid_points=3", "fit.type_steps=20"])
    truth = np.array([0.8, 0.7, 0.3, 0.6], np.float32)
    prm = M.make_params(jnp.asarray(truth), config=common.human_config(cfg))
    n, length = 24, 24
    ra = jax.random.categorical(jax.random.key(1), jnp.log(jnp.asarray(L.DEFAULT_ROBOT_PROBS)), shape=(n, length))
    codes = jax.vmap(lambda k, r: L.simulate(k, prm, r)[2])(jax.random.split(jax.random.key(2), n), ra.astype(jnp.int32))
    codes, ra = np.asarray(codes), np.asarray(ra)
    cls = np.asarray(code_to_class(codes))
    rows = [dict(pair=i, type_id=0, task=0, subtask=0, step=t, robot_action=int(ra[i, t]), obs_class=int(cls[i, t]),
                 code9=int(codes[i, t])) for i in range(n) for t in range(length)]
    pd.DataFrame(rows).to_parquet(tmp_path / "robot.parquet")
    _run(cfg, tmp_path)
    out = tmp_path / "fit"
    rep = pd.read_parquet(out / "fit_report.parquet")
    assert rep.loglik_after.iloc[0] > rep.loglik_before.iloc[0], "EM must raise the likelihood of the data"
    assert validate(load_model(out / "model.pomdpx")) == []
    types = pd.read_parquet(out / "types.parquet")
    assert len(types) == 1 and types.n_sequences.iloc[0] == n
    fitted = types[["expertise", "stamina", "attention", "collaborativeness"]].to_numpy()[0]
    assert np.all((fitted >= 0) & (fitted <= 1)) and np.all(np.isfinite(types.loglik))
    assert np.abs(fitted - truth).max() < 0.35


def test_stage_refuses_bad_inputs(tmp_path):
    empty = tmp_path / "empty.parquet"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.parquet: empty file"):
        _run(_cfg([f"fit.inputs=[{empty}]"]), tmp_path)
    with pytest.raises(FileNotFoundError, match="missing.csv: no such file"):
        _run(_cfg([f"fit.inputs=[{tmp_path / 'missing.csv'}]"]), tmp_path)
    bad = tmp_path / "bad.csv"
    pd.DataFrame([dict(sequence=0, step=0, action="fly", observation=0)]).to_csv(bad, index=False)
    with pytest.raises(ValueError, match="bad.csv: row 0: unknown action 'fly'"):
        _run(_cfg([f"fit.inputs=[{bad}]", "fit.method=em"]), tmp_path)
    with pytest.raises(ValueError, match="fit.method is 'magic'"):
        _run(_cfg([f"fit.inputs=[{bad}]", "fit.method=magic"]), tmp_path)


def test_empty_inputs_depend_on_the_simulated_step_table():
    from pipelines import fit

    assert fit.upstream(_cfg([])) == ("abps_models",)
    assert fit.upstream(_cfg(["fit.inputs=[x.csv]"])) == ()
