"""SARSOP .policy files: round trip, APPL-written text, bounds sentinels, and refusal of malformed files."""

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from fabric_jax.models.io import load_model
from fabric_jax.solvers.policy import Policy
from fabric_jax.solvers.policy_io import PolicyFileError, parse_policy, policy_to_xml, read_policy, write_policy


def _policy(alphas, actions, valid=None):
    alphas = np.asarray(alphas, np.float32)
    k = len(alphas)
    return Policy(
        alphas=alphas, actions=np.asarray(actions, np.int32),
        valid=np.ones(k, bool) if valid is None else np.asarray(valid, bool),
        lower=np.float32(1.0), upper=np.float32(2.0), iterations=np.int32(5), converged=np.bool_(True),
    )


@pytest.fixture(scope="module")
def tiger(bench_dir):
    return load_model(bench_dir / "Tiger.pomdp")


# A file as APPL's pomdpsol writes it (default 6-digit precision, trailing space, one line per vector),
# plus one SparseVector, which APPL's reader also accepts.
APPL_TEXT = """<?xml version="1.0" encoding="ISO-8859-1"?>
<Policy version="0.1" type="value" model="Tiger.pomdp" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="policyx.xsd">
<AlphaVector vectorLength="2" numObsValue="1" numVectors="3">
<Vector action="0" obsValue="0">19.3713 19.3713 </Vector>
<Vector action="1" obsValue="0">-81.5975 28.4025 </Vector>
<SparseVector action="2" obsValue="0"><Entry>0 28.4025</Entry><Entry>1 -81.5975</Entry></SparseVector>
</AlphaVector> </Policy>
"""


def test_round_trip_keeps_valid_vectors_exactly(tmp_path):
    rng = np.random.default_rng(0)
    alphas = rng.normal(scale=50, size=(6, 4)).astype(np.float32)
    valid = np.array([True, False, True, True, False, True])
    pol = _policy(alphas, [0, 1, 2, 1, 0, 3], valid)
    path = write_policy(pol, tmp_path / "sub" / "p.policy", model_name="m")
    back = read_policy(path)
    np.testing.assert_array_equal(back.alphas, alphas[valid])
    np.testing.assert_array_equal(back.actions, np.array([0, 2, 1, 3]))
    assert back.valid.all() and back.alphas.dtype == np.float32
    # No bounds in the file: documented sentinels, never NaN.
    assert back.lower == -np.inf and back.upper == np.inf
    assert int(back.iterations) == 0 and not bool(back.converged)


def test_written_file_has_appl_layout(tmp_path):
    pol = _policy([[1.5, -2.25], [3.0, 0.125]], [0, 2])
    path = write_policy(pol, tmp_path / "t.policy", model_name='ti"ger')
    raw = path.read_bytes()
    assert raw.startswith(b'<?xml version="1.0" encoding="ISO-8859-1"?>\n<Policy version="0.1" type="value"')
    root = ET.fromstring(raw)
    assert root.tag == "Policy" and root.get("model") == 'ti"ger' and root.get("type") == "value"
    (av,) = list(root)
    assert (av.tag, av.get("vectorLength"), av.get("numObsValue"), av.get("numVectors")) == ("AlphaVector", "2", "1", "2")
    vecs = list(av)
    assert [v.get("action") for v in vecs] == ["0", "2"] and all(v.get("obsValue") == "0" for v in vecs)
    # APPL's reader scans whitespace-separated numbers: every value is followed by a space.
    assert vecs[0].text == "1.5 -2.25 "


def test_reads_appl_text_with_model_sets_lower_bound_at_b0(tiger):
    pol = parse_policy(APPL_TEXT, "appl.policy", model=tiger)
    np.testing.assert_allclose(pol.alphas, [[19.3713, 19.3713], [-81.5975, 28.4025], [28.4025, -81.5975]], rtol=1e-6)
    np.testing.assert_array_equal(pol.actions, [0, 1, 2])
    assert pol.action_names == tiger.actions
    assert float(pol.lower) == pytest.approx(19.3713, rel=1e-6)  # b0 = (0.5, 0.5): the listen vector
    assert pol.upper == np.inf


def test_no_nan_written_and_batched_refused(tmp_path):
    bad = _policy([[1.0, np.nan]], [0])
    with pytest.raises(PolicyFileError, match=r"alpha vector 0 entry 1 is nan"):
        write_policy(bad, tmp_path / "x.policy")
    assert not (tmp_path / "x.policy").exists()
    batched = _policy(np.zeros((2, 3, 2)), np.zeros((2, 3)))
    with pytest.raises(PolicyFileError, match="unbatched"):
        policy_to_xml(batched)


def _mutate(old, new):
    assert old in APPL_TEXT
    return APPL_TEXT.replace(old, new)


@pytest.mark.parametrize(
    "text, pattern",
    [
        (_mutate("-81.5975 28.4025 </Vector>", "-81.5975 28.4O25 </Vector>"), r"bad\.policy:5: <Vector> entry 1: token '28\.4O25' is not a number"),
        (_mutate("19.3713 19.3713 ", "19.3713 "), r"bad\.policy:4: <Vector> has 1 values, vectorLength is 2"),
        (_mutate('numVectors="3"', 'numVectors="4"'), r"bad\.policy:3: <AlphaVector> numVectors=4 but 3 vectors follow"),
        (_mutate('numObsValue="1"', 'numObsValue="2"'), r"bad\.policy:3: .*numObsValue=2.*MOMDP"),
        (_mutate('<Vector action="1" obsValue="0">', '<Vector obsValue="0">'), r"bad\.policy:5: <Vector> has no attribute 'action'"),
        (_mutate('action="1"', 'action="one"'), r"bad\.policy:5: <Vector> attribute action='one' is not an integer"),
        (_mutate("<Entry>1 -81.5975</Entry>", "<Entry>7 -81.5975</Entry>"), r"bad\.policy:6: <Entry> index 7 out of range"),
        (_mutate("</Vector>\n<SparseVector", "</Vectr>\n<SparseVector"), r"bad\.policy:5:\d+: not well-formed XML"),
        (_mutate('type="value"', 'type="action"'), r'only type="value"'),
        (_mutate("<Policy ", "<Polic ").replace("</Policy>", "</Polic>"), r"root element is <Polic>"),
        (_mutate("19.3713 19.3713 ", "19.3713 inf "), r"bad\.policy:4: <Vector> entry 1: value 'inf' is not finite"),
    ],
)
def test_malformed_files_are_refused_naming_line_and_element(text, pattern):
    with pytest.raises(PolicyFileError, match=pattern):
        parse_policy(text, "bad.policy")


def test_model_mismatch_is_refused(tiger, tmp_path):
    path = write_policy(_policy(np.zeros((1, 3)), [0]), tmp_path / "three.policy")
    with pytest.raises(PolicyFileError, match=r"three\.policy:3: <AlphaVector> vectorLength=3 but model .* has 2 states"):
        read_policy(path, model=tiger)
    path = write_policy(_policy(np.zeros((1, 2)), [5]), tmp_path / "act.policy")
    with pytest.raises(PolicyFileError, match=r"act\.policy:4: <Vector> action=5 is out of range \(model has 3 actions\)"):
        read_policy(path, model=tiger)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(PolicyFileError, match=r"nope\.policy: cannot read policy file"):
        read_policy(tmp_path / "nope.policy")
