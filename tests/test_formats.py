"""POMDPX and Cassandra import/export: every reference file loads, round-trips, bad input is named."""

import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabric_jax.models.cassandra import parse_pomdp, write_pomdp
from fabric_jax.models.io import ModelFormatError, load_model, save_model
from fabric_jax.models.pomdp import MDP, POMDP, ModelError
from fabric_jax.models.pomdpx import parse_pomdpx, write_pomdpx

# same location rule as tests/conftest.py (needed at collection time for parametrisation)
_SHARED = Path(os.environ.get("FABRIC_SHARED") or Path(__file__).resolve().parent / "data")


def _model_files():
    files = []
    for root in (_SHARED / "reference", _SHARED / "benchmarks"):
        files += [p for p in sorted(root.rglob("*")) if p.suffix.lower() in (".pomdpx", ".pomdp")]
    return [p for p in files if "malformed" not in p.parts]


MODEL_FILES = _model_files()
IDS = [str(p.relative_to(_SHARED)) for p in MODEL_FILES]
FIELDS = ("T", "O", "R", "b0", "gamma")


def assert_same(m1, m2):
    assert type(m1) is type(m2)
    for f in FIELDS:
        if hasattr(m1, f):
            a, b = np.asarray(getattr(m1, f)), np.asarray(getattr(m2, f))
            assert a.dtype == np.float64 and b.dtype == np.float64, f
            assert np.array_equal(a, b), f"{f} differs"
    assert m1.states == m2.states and m1.actions == m2.actions
    assert getattr(m1, "observations", ()) == getattr(m2, "observations", ())


def test_reference_files_found():
    """The parametrised tests below cover the reference and benchmark model files (57 in the data)."""
    assert len(MODEL_FILES) >= 57


@pytest.mark.parametrize("path", MODEL_FILES, ids=IDS)
def test_every_model_file_imports_and_round_trips(path, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the reference rows sum to 1: no normalisation warning expected
        m = load_model(path)
    assert isinstance(m, (POMDP, MDP))
    assert m.states and m.actions and m.name == path.stem
    out = tmp_path / ("copy" + ".pomdpx")
    save_model(m, out)
    assert_same(m, load_model(out))
    if isinstance(m, POMDP):
        out2 = tmp_path / "copy.pomdp"
        save_model(m, out2)
        assert_same(m, load_model(out2))
        assert m.observations
    else:
        with pytest.raises(ValueError, match="no MDPs"):
            write_pomdp(m)


def test_malformed_reference_file_refused_with_file_line_token(reference_dir):
    path = reference_dir / "malformed" / "beginner_tired_collaborative_typo.POMDPx"
    with pytest.raises(ModelFormatError) as ei:
        load_model(path)
    e = ei.value
    assert e.line == 127 and e.token == "0s" and e.element == "ProbTable"
    assert "beginner_tired_collaborative_typo.POMDPx:127: bad number '0s' in <ProbTable> (expected a probability)" in str(e)
    assert e.path == str(path)


def test_tiger_cassandra_equals_tiger_pomdpx(bench_dir):
    a, b = load_model(bench_dir / "Tiger.pomdp"), load_model(bench_dir / "Tiger.pomdpx")
    assert_same(a, b)
    assert a.gamma == 0.95 and a.T.shape == (3, 2, 2)
    # listen: identity transition, -1 reward; opening the tiger's door: -100
    np.testing.assert_array_equal(a.T[0], np.eye(2))
    assert a.R[a.action_index("open-left"), a.state_index("tiger-left"), 0] == -100


def test_hallway_shapes(bench_dir):
    h = load_model(bench_dir / "Hallway.pomdp")
    assert (h.n_states, h.n_actions, h.n_obs) == (60, 5, 21)
    assert h.states[0] == "s0" and h.observations[-1] == "o20"
    assert h.R[0, 0, 56] == 1.0 and h.R[0, 0, 0] == 0.0
    assert h.b0[-4:].sum() == 0.0


def test_reward_on_next_state_broadcast_over_state(reference_dir):
    m = load_model(reference_dir / "robot_models" / "user_study" / "exp1_proactive.pomdpx")
    assert (m.n_states, m.n_actions, m.n_obs) == (12, 5, 14)
    s_next = m.state_index("GlobalSuccess")
    assert np.all(m.R[m.action_index("grasp"), :, s_next] == 12)
    assert np.all(m.R == m.R[:, :1, :])


def test_load_model_suffix_dispatch(tmp_path, bench_dir):
    text = (bench_dir / "Tiger.pomdpx").read_text()
    p = tmp_path / "t.POMDPx"
    p.write_text(text)
    assert isinstance(load_model(p), POMDP)
    with pytest.raises(ValueError, match="unknown model file suffix"):
        load_model(tmp_path / "t.xml")


def test_importing_models_does_not_import_mujoco_or_hydra():
    code = ("import sys, fabric_jax.models.io, fabric_jax.models.pomdpx, fabric_jax.models.cassandra, "
            "fabric_jax.models.library; bad = [m for m in ('mujoco', 'hydra', 'mujoco.mjx') if m in sys.modules];"
            " assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


# --------------------------------------------------------------------------- POMDPX details and errors

SMALL = """<?xml version='1.0' encoding='ISO-8859-1'?>
<pomdpx version='0.1'>
<Discount>0.9</Discount>
<Variable>
<StateVar vnamePrev="state_0" vnameCurr="state_1" fullyObs="false">
<ValueEnum>left right</ValueEnum>
</StateVar>
<ObsVar vname="obs_sensor"><NumValues>2</NumValues></ObsVar>
<ActionVar vname="action_agent"><ValueEnum>stay go</ValueEnum></ActionVar>
<RewardVar vname="reward_agent"/>
</Variable>
<InitialStateBelief><CondProb><Var>state_0</Var><Parent>null</Parent>
<Parameter type="TBL"><Entry><Instance>-</Instance><ProbTable>uniform</ProbTable></Entry></Parameter>
</CondProb></InitialStateBelief>
<StateTransitionFunction><CondProb><Var>state_1</Var><Parent>action_agent state_0</Parent>
<Parameter type="TBL">
<Entry><Instance>stay - -</Instance><ProbTable>identity</ProbTable></Entry>
<Entry><Instance>go - -</Instance><ProbTable>
0.2 0.8
0.8 0.2
</ProbTable></Entry>
</Parameter></CondProb></StateTransitionFunction>
<ObsFunction><CondProb><Var>obs_sensor</Var><Parent>action_agent state_1</Parent>
<Parameter type="TBL">
<Entry><Instance>* - -</Instance><ProbTable>0.9 0.1 0.1 0.9</ProbTable></Entry>
<Entry><Instance>go right *</Instance><ProbTable>0.5</ProbTable></Entry>
</Parameter></CondProb></ObsFunction>
<RewardFunction><Func><Var>reward_agent</Var><Parent>action_agent state_1</Parent>
<Parameter type="TBL">
<Entry><Instance>* right</Instance><ValueTable>1.5</ValueTable></Entry>
<Entry><Instance>go *</Instance><ValueTable>-0.25</ValueTable></Entry>
</Parameter></Func></RewardFunction>
</pomdpx>
"""


def test_pomdpx_wildcards_shorthands_and_overwrite():
    m = parse_pomdpx(SMALL, "small.pomdpx")
    assert m.observations == ("o0", "o1") and m.name == "small"
    np.testing.assert_array_equal(m.b0, [0.5, 0.5])
    np.testing.assert_array_equal(m.T[0], np.eye(2))
    np.testing.assert_array_equal(m.T[1], [[0.2, 0.8], [0.8, 0.2]])
    np.testing.assert_array_equal(m.O[0], [[0.9, 0.1], [0.1, 0.9]])
    np.testing.assert_array_equal(m.O[1], [[0.9, 0.1], [0.5, 0.5]])  # later entry overwrites
    np.testing.assert_array_equal(m.R[0], [[0, 1.5], [0, 1.5]])  # (a, s') broadcast over s
    np.testing.assert_array_equal(m.R[1], [[-0.25, -0.25], [-0.25, -0.25]])
    assert_same(m, parse_pomdpx(write_pomdpx(m), "again.pomdpx"))


def _err(text, source="bad.pomdpx"):
    with pytest.raises(ModelFormatError) as ei:
        parse_pomdpx(text, source)
    return ei.value


def _line_of(text, needle):
    return next(i for i, ln in enumerate(text.splitlines(), 1) if needle in ln)


def test_pomdpx_unknown_state_in_instance():
    text = SMALL.replace("go right *", "go middle *")
    e = _err(text)
    assert e.token == "middle" and e.line == _line_of(text, "go middle *")
    assert str(e).startswith(f"bad.pomdpx:{e.line}: unknown state 'middle'") and "left right" in str(e)


def test_pomdpx_unknown_action_in_instance():
    text = SMALL.replace("<Instance>go - -", "<Instance>jump - -")
    e = _err(text)
    assert e.token == "jump" and "unknown action 'jump'" in str(e) and "stay go" in str(e)
    assert e.line == _line_of(text, "jump - -")


def test_pomdpx_wrong_number_of_entries():
    text = SMALL.replace("0.9 0.1 0.1 0.9", "0.9 0.1 0.1")
    e = _err(text)
    assert e.element == "ProbTable" and e.line == _line_of(text, "0.9 0.1 0.1")
    assert "3 number(s)" in str(e) and "expected 4" in str(e)


def test_pomdpx_missing_discount():
    e = _err(SMALL.replace("<Discount>0.9</Discount>", ""))
    assert "missing <Discount>" in str(e) and e.line == 2 and str(e).startswith("bad.pomdpx:2:")


def test_pomdpx_unknown_shorthand():
    text = SMALL.replace("identity", "diagonal")
    e = _err(text)
    assert e.token == "diagonal" and e.line == _line_of(text, "diagonal")
    assert "unknown shorthand 'diagonal' in <ProbTable>" in str(e) and "'identity' or 'uniform'" in str(e)


def test_pomdpx_bad_number_in_value_table():
    text = SMALL.replace("<ValueTable>1.5<", "<ValueTable>1.5x<")
    e = _err(text)
    assert e.token == "1.5x" and e.element == "ValueTable" and "expected a number" in str(e)


def test_pomdpx_xml_not_well_formed_names_file_and_line():
    text = SMALL.replace("</StateVar>", "</StateVr>")
    e = _err(text)
    assert e.line == _line_of(text, "</StateVr>") and "not well-formed" in str(e)
    assert str(e).startswith(f"bad.pomdpx:{e.line}:")


def test_pomdpx_wrong_instance_arity():
    text = SMALL.replace("go right *", "go right")
    e = _err(text)
    assert e.element == "Instance" and "expected 3" in str(e)


def test_pomdpx_partial_observability_needs_obsvar():
    text = SMALL.replace('<ObsVar vname="obs_sensor"><NumValues>2</NumValues></ObsVar>', "")
    assert "no <ObsVar>" in str(_err(text))


# --------------------------------------------------------------------------- normalisation


def test_row_not_summing_to_one_normalised_with_warning_or_refused(tmp_path):
    p = tmp_path / "drift.pomdpx"
    p.write_text(SMALL.replace("0.2 0.8\n0.8 0.2", "0.2 0.8\n0.8 0.1"))
    with pytest.warns(UserWarning, match=r"(?s)drift\.pomdpx.*T\[a=go, s=right\]: row summed to 0.9"):
        m = load_model(p)
    np.testing.assert_allclose(m.T[1, 1], [8 / 9, 1 / 9])
    with pytest.raises(ModelError) as ei:
        load_model(p, normalise=False)
    assert "drift.pomdpx" in str(ei.value) and "T[a=go, s=right]" in str(ei.value)
    # within atol: accepted without warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_model(p, atol=0.2)


def test_negative_probability_refused():
    e = _err(SMALL.replace("0.2 0.8\n0.8 0.2", "0.2 0.8\n-0.8 0.2"))
    assert e.token == "-0.8" and "expected a probability" in str(e)


# --------------------------------------------------------------------------- Cassandra details and errors

CASS = """# a small test model
discount: 0.9
values: cost
states: left right
actions: stay go
observations: 2
start include: right

T: stay
identity
T: go : left
0.2 0.8
T: go : right : left 0.8
T: go : right : right 0.2
O: * : *
uniform
O: go : right : o0 0.75
O: go : right : o1 0.25
R: stay : * : * : * 1
R: go : left : right : o0 4
R: go : left : right : o1 8
"""


def test_cassandra_forms_cost_and_observation_dependent_reward():
    m = parse_pomdp(CASS, "small.pomdp")
    np.testing.assert_array_equal(m.b0, [0, 1])
    np.testing.assert_array_equal(m.T[0], np.eye(2))
    np.testing.assert_array_equal(m.T[1], [[0.2, 0.8], [0.8, 0.2]])
    np.testing.assert_array_equal(m.O[1], [[0.5, 0.5], [0.75, 0.25]])
    assert m.R[0, 0, 1] == -1.0  # cost -> negated
    # reward depends on o: expectation over O[go, right, :] = 0.75*4 + 0.25*8 = 5, negated
    assert m.R[1, 0, 1] == pytest.approx(-5.0)
    assert m.R[1, 1, 0] == 0.0
    assert_same(m, parse_pomdp(write_pomdp(m), "again.pomdp"))


def test_cassandra_start_forms():
    base = CASS.replace("start include: right\n", "")
    np.testing.assert_array_equal(parse_pomdp(base, "x").b0, [0.5, 0.5])  # default uniform
    np.testing.assert_array_equal(parse_pomdp(base.replace("observations: 2", "observations: 2\nstart: left"), "x").b0, [1, 0])
    np.testing.assert_array_equal(parse_pomdp(base.replace("observations: 2", "observations: 2\nstart: 0.3 0.7"), "x").b0, [0.3, 0.7])
    np.testing.assert_array_equal(parse_pomdp(base.replace("observations: 2", "observations: 2\nstart exclude: left"), "x").b0, [0, 1])


def _cerr(text):
    with pytest.raises(ModelFormatError) as ei:
        parse_pomdp(text, "bad.pomdp")
    return ei.value


def test_cassandra_bad_keyword():
    text = CASS.replace("T: go : left", "X: go : left")
    e = _cerr(text)
    assert e.token == "X" and e.line == _line_of(text, "X: go")
    assert str(e).startswith(f"bad.pomdp:{e.line}: unexpected token 'X'") and "T:, O:, R:" in str(e)
    text = CASS.replace("discount:", "discont:")
    e = _cerr(text)
    assert e.token == "discont" and e.line == 2 and "expected a keyword (discount:" in str(e)


def test_cassandra_too_few_numbers():
    text = CASS.replace("T: go : left\n0.2 0.8", "T: go : left\n0.2")
    e = _cerr(text)
    assert "too few numbers: got 1" in str(e) and "expected 2 numbers" in str(e)
    assert e.element == "T:" and e.line == _line_of(text, "T: go : right : left")


def test_cassandra_too_many_numbers():
    e = _cerr(CASS.replace("0.2 0.8", "0.2 0.8 0.1"))
    assert "unexpected token '0.1' after the entry" in str(e)


def test_cassandra_unknown_state_and_bad_number():
    e = _cerr(CASS.replace("T: go : right : left 0.8", "T: go : middle : left 0.8"))
    assert e.token == "middle" and "unknown state 'middle'" in str(e) and "left right" in str(e)
    e = _cerr(CASS.replace("T: go : right : left 0.8", "T: go : right : left 0.8q"))
    assert e.token == "0.8q" and "bad number '0.8q' in 'T:' (expected a probability)" in str(e)


def test_cassandra_missing_discount():
    assert "missing 'discount:'" in str(_cerr(CASS.replace("discount: 0.9\n", "")))


def test_pomdpx_parent_order_and_reward_on_state_and_next_state():
    m = parse_pomdpx(SMALL, "a.pomdpx")
    swapped = (SMALL.replace("<Parent>action_agent state_0</Parent>", "<Parent>state_0 action_agent</Parent>")
               .replace("<Instance>stay - -</Instance>", "<Instance>- stay -</Instance>")
               .replace("<Instance>go - -</Instance>", "<Instance>- go -</Instance>"))
    np.testing.assert_array_equal(parse_pomdpx(swapped, "b.pomdpx").T, m.T)
    three = (SMALL.replace("<Parent>action_agent state_1</Parent>\n<Parameter type=\"TBL\">\n<Entry><Instance>* right",
                           "<Parent>action_agent state_0 state_1</Parent>\n<Parameter type=\"TBL\">\n"
                           "<Entry><Instance>* left right")
             .replace("<Instance>go *</Instance>", "<Instance>go * *</Instance>"))
    m3 = parse_pomdpx(three, "c.pomdpx")
    np.testing.assert_array_equal(m3.R[0], [[0, 1.5], [0, 0]])
    np.testing.assert_array_equal(m3.R[1], np.full((2, 2), -0.25))
    assert_same(m3, parse_pomdpx(write_pomdpx(m3), "c2.pomdpx"))
    assert_same(m3, parse_pomdp(write_pomdp(m3), "c3.pomdp"))


@st.composite
def _models(draw):
    S, A, Z = draw(st.integers(1, 4)), draw(st.integers(1, 3)), draw(st.integers(1, 3))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))

    def stoch(*shape):
        x = rng.random(shape) ** 3  # awkward floats, some tiny
        return x / x.sum(-1, keepdims=True)

    R = rng.normal(size=(A, S, S)) * 10.0 ** rng.integers(-8, 8)
    if draw(st.booleans()):
        R = np.broadcast_to(R[:, :1, :], R.shape).copy()
    R[rng.random(R.shape) < 0.3] = 0.0
    named = draw(st.booleans())
    return POMDP(T=stoch(A, S, S), O=stoch(A, S, Z), R=R, gamma=np.float64(draw(st.floats(0.01, 1.0))),
                 b0=stoch(S), states=tuple(f"st_{i}" if named else f"s{i}" for i in range(S)),
                 actions=tuple(f"act-{i}" if named else f"a{i}" for i in range(A)),
                 observations=tuple(f"ob.{i}" if named else f"o{i}" for i in range(Z)))


@settings(max_examples=40, deadline=None)
@given(_models())
def test_round_trip_exact_on_random_models(m):
    assert_same(m, parse_pomdpx(write_pomdpx(m), "r.pomdpx"))
    assert_same(m, parse_pomdp(write_pomdp(m), "r.pomdp"))
