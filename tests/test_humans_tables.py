"""Shipped trait tables vs the reference files; the trait blend (corners, validity)."""

import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from fabric_jax.humans import gen_tables, spec
from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES, TRAITS, TRAIT_EXTREMES
from fabric_jax.humans.tables import DATA_FILE, TableError, blend_numpy, governed_rows, load_tables
from fabric_jax.models.io import load_model
from fabric_jax.models.pomdp import MDP, check


@pytest.fixture(scope="module")
def tables():
    return load_tables()


def test_shipped_tables_equal_reference_files_loaded_by_importer(reference_dir, tables):
    for name in gen_tables.TABLE_NAMES:
        m = load_model(reference_dir / f"human_models/traits/{name}.POMDPx")
        assert tuple(m.states) == HUMAN_STATES and tuple(m.actions) == HUMAN_ACTIONS
        np.testing.assert_allclose(tables["T"][name], np.asarray(m.T), atol=1e-12, err_msg=name)
        np.testing.assert_allclose(tables["R"][name], np.asarray(m.R)[:, 0, :], atol=1e-12, err_msg=name)
        assert tables["gamma"] == pytest.approx(float(m.gamma))


def test_generator_reproduces_shipped_file(reference_dir):
    assert gen_tables.build(reference_dir) == json.loads(DATA_FILE.read_text())


def _corner_expected_rows(corner):
    """Rows whose corner value is exactly one extreme's row: governed by one trait, or shared
    with attention at its attentive (= average) end."""
    gov = governed_rows()
    owners = {}
    for t, rows in gov.items():
        for r in rows:
            owners.setdefault(r, []).append(t)
    out = {}
    for row, ts in owners.items():
        active = [t for t in ts if not (t == "attention" and corner[TRAITS.index("attention")] == 1)]
        if len(active) == 1:
            t = active[0]
            out[row] = TRAIT_EXTREMES[t][corner[TRAITS.index(t)]]
        elif not active:
            out[row] = "average"
    return out


@pytest.mark.parametrize("i", range(16))
def test_corners_reproduce_their_extreme_tables_exactly(tables, i):
    corner = tuple((i >> (3 - k)) & 1 for k in range(4))
    T, R = blend_numpy(np.array(corner, float))
    expected = _corner_expected_rows(corner)
    assert len(expected) >= 7
    for (a, s), src in expected.items():
        ai, si = HUMAN_ACTIONS.index(a), HUMAN_STATES.index(s)
        np.testing.assert_allclose(T[ai, si], tables["T"][src][ai, si], atol=1e-12, err_msg=f"{a}/{s} vs {src}")
    gov = {r for rows in governed_rows().values() for r in rows}
    for ai, a in enumerate(HUMAN_ACTIONS):  # rows no trait governs stay average
        for si, s in enumerate(HUMAN_STATES):
            if (a, s) not in gov:
                np.testing.assert_allclose(T[ai, si], tables["T"]["average"][ai, si], atol=1e-12)
    # rewards: entries only one extreme pair changes are that extreme's reward
    for k, t in enumerate(TRAITS):
        lo, hi = TRAIT_EXTREMES[t]
        src = tables["R"][(lo, hi)[corner[k]]]
        others = [tables["R"][n] for tt in TRAITS if tt != t for n in TRAIT_EXTREMES[tt]]
        only = np.all([np.isclose(o, tables["R"]["average"]) for o in others], axis=0)
        np.testing.assert_allclose(R[only], src[only], atol=1e-12, err_msg=t)


def test_each_trait_governs_the_documented_rows():
    gov = governed_rows()
    assert {a for a, _ in gov["expertise"]} == {"graspAttempt"}
    assert {a for a, _ in gov["stamina"]} == {"lookAround", "idle"}
    assert ("lookAround", "NoAttention") in gov["stamina"]
    assert {s for _, s in gov["collaborativeness"]} == {"RobotInterfered", "WarningTheRobot", "RobotIsWarned"}


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=4, max_size=4))
def test_blend_is_a_valid_mdp_for_any_traits(x):
    T, R = blend_numpy(np.array(x))
    check(MDP(T=T, R=np.broadcast_to(R[:, None, :], T.shape), gamma=0.98, b0=np.eye(12)[0],
              states=HUMAN_STATES, actions=HUMAN_ACTIONS), atol=1e-9)
    assert np.all(np.isfinite(R))


def test_blend_moves_linearly_between_extremes_in_single_trait_rows(tables):
    ai, si = spec.action("graspAttempt"), spec.state("FailedToGrasp")
    T, _ = blend_numpy([0.25, 1, 1, 1])
    np.testing.assert_allclose(T[ai, si], 0.75 * tables["T"]["beginner"][ai, si] + 0.25 * tables["T"]["expert"][ai, si])


def test_bad_table_file_is_refused_with_file_and_field(tmp_path):
    doc = json.loads(DATA_FILE.read_text())
    doc["tables"]["tired"]["T"][1][0][0] += 0.5
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(TableError, match=r"bad.json: tables.tired.T: row \(a=lookAround, s=TaskHuman\) sums to"):
        load_tables(bad)
    doc["schema"] = "nope"
    bad.write_text(json.dumps(doc))
    with pytest.raises(TableError, match="schema"):
        load_tables(bad)
