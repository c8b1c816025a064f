"""Factored POMDPX (several state variables, CPTs, TBL parameters) read into the flat model; MOMDP .policy files."""

import numpy as np
import pytest

from fabric_jax.models.generators import rock_sample, rock_sample_pomdpx
from fabric_jax.models.io import ModelFormatError, load_model
from fabric_jax.models.pomdpx import parse_pomdpx
from fabric_jax.solvers.pbvi import PBVIConfig, solve_pomdp
from fabric_jax.solvers.policy_io import parse_policy, policy_to_xml, read_policy, write_policy


@pytest.fixture(scope="module")
def rs21_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("fx") / "rocksample_2_1.pomdpx"
    rock_sample_pomdpx(2, 1, path=path)
    return path


@pytest.mark.parametrize("n,k", [(2, 1), (3, 2)])
def test_factored_rocksample_reads_into_the_flat_generator_model(n, k):
    flat = rock_sample(n, k)
    fx = parse_pomdpx(rock_sample_pomdpx(n, k), "rs.pomdpx")
    np.testing.assert_array_equal(fx.T, flat.T)
    np.testing.assert_array_equal(fx.R, flat.R)
    np.testing.assert_array_equal(fx.b0, flat.b0)
    # the robot variable is fullyObs: the flat observation is (sensor, robot cell); summed over the cell it is
    # the generator's sensor model, and the cell part is the robot's next cell exactly
    P = n * n + 1
    O = np.asarray(fx.O).reshape(fx.n_actions, fx.n_states, 3, P)
    np.testing.assert_allclose(O.sum(-1), flat.O, atol=1e-12)
    cell = np.arange(fx.n_states) // 2 ** k
    assert np.all(O.sum(2)[:, np.arange(fx.n_states), cell] == 1.0)
    assert fx.n_obs == 3 * P and fx.states[1] == "x0y0_" + "_".join(["bad"] * (k - 1) + ["good"])
    assert fx.actions == flat.actions


def test_factored_file_loads_and_solves_like_the_flat_model(rs21_file):
    m = load_model(rs21_file)
    cfg = PBVIConfig(n_beliefs=16, max_iter=60)
    pf, pl = solve_pomdp(m, cfg), solve_pomdp(rock_sample(2, 1), cfg)
    # the robot's cell is known either way (deterministic moves from a known start): same values
    assert float(pf.lower) == pytest.approx(float(pl.lower), rel=1e-3)
    assert float(pf.lower) <= float(pf.upper) + 1e-4


def test_factored_errors_name_the_file_and_the_variable():
    text = rock_sample_pomdpx(2, 1)
    start = text.index("<CondProb>\n<Var>rock0_1</Var>")
    end = text.index("</CondProb>", start) + len("</CondProb>")
    with pytest.raises(ModelFormatError, match=r"rs\.pomdpx:\d+: no <CondProb> for rock0_1"):
        parse_pomdpx(text[:start] + text[end:], "rs.pomdpx")
    bad = text.replace("<Parent>action_robot robot_0 rock0_0</Parent>", "<Parent>action_robot robot_0 nope</Parent>")
    with pytest.raises(ModelFormatError, match=r"parent 'nope'"):
        parse_pomdpx(bad, "rs.pomdpx")


def test_momdp_policy_files_round_trip_through_the_flat_policy(rs21_file, tmp_path):
    m = load_model(rs21_file)
    pol = solve_pomdp(m, PBVIConfig(n_beliefs=16, max_iter=60))
    X = 5  # the robot variable's values: the fully observed part, major in the flat state order
    out = write_policy(pol, tmp_path / "rs.policy", model_name=rs21_file.name, observed_values=X)
    text = out.read_text()
    assert 'numObsValue="5"' in text and 'vectorLength="2"' in text and 'obsValue="4"' in text
    back = read_policy(out, model=m)
    # b0 has a known robot cell, so the restricted vectors give the solver's value there
    assert float(back.lower) == pytest.approx(float(pol.lower), rel=1e-5)
    worst = float(np.min(m.R)) / (1 - float(m.gamma))
    assert np.all(np.asarray(back.alphas) >= np.float32(worst))
    with pytest.raises(ValueError, match="pass the model"):
        parse_policy(text, "rs.policy")
    with pytest.raises(ValueError, match="numObsValue=5 x vectorLength=2 = 10 but model"):
        parse_policy(text, "rs.policy", model=rock_sample(3, 1))
    assert 'numObsValue="1"' in policy_to_xml(pol)  # the flat form stays the default
