"""The product's built-in models equal the reference files, load without ../shared, and validate."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from fabric_jax.models import library
from fabric_jax.models.io import ModelFormatError, load_model
from fabric_jax.models.pomdp import MDP, POMDP, ModelError

REPO = Path(__file__).resolve().parents[1]
FIELDS = ("T", "O", "R", "b0", "gamma")


def assert_equal_models(a, b):
    assert type(a) is type(b)
    for f in FIELDS:
        if hasattr(a, f):
            assert np.array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f))), f
    assert a.states == b.states and a.actions == b.actions
    assert getattr(a, "observations", ()) == getattr(b, "observations", ())


@pytest.fixture(scope="module")
def ref(reference_dir):
    return reference_dir / "robot_models"


def test_user_study_apomdp_equals_reference(ref):
    m = library.user_study_apomdp()
    assert isinstance(m, POMDP) and (m.n_states, m.n_actions, m.n_obs) == (12, 5, 14)
    assert m.states[-1] == "HumanDoingOk" and "NotWantHelp" in m.states
    assert m.actions == ("idle", "grasp", "cancel", "point", "graspPlanning")
    assert m.gamma == 0.98 and m.b0[m.state_index("TaskHuman")] == 1.0
    assert_equal_models(m, load_model(ref / "user_study" / "exp1_proactive.pomdpx", normalise=False))


def test_simulation_apomdp_equals_reference(ref):
    m = library.simulation_apomdp()
    assert isinstance(m, POMDP) and (m.n_states, m.n_actions, m.n_obs) == (11, 5, 12)
    assert "NoNeedHelp" in m.states and "HumanDoingOk" not in m.states
    assert_equal_models(m, load_model(ref / "sim_library" / "base.pomdpx", normalise=False))


@pytest.mark.parametrize("study,path", [("user_study", "user_study/exp1_reactive.pomdpx"),
                                        ("simulation", "sim_library/reactive.pomdpx")])
def test_reactive_mdp_equals_reference(ref, study, path):
    m = library.reactive_mdp(study)
    assert isinstance(m, MDP) and (m.n_states, m.n_actions) == (6, 3)
    assert m.states == ("TaskHuman", "GlobalSuccess", "HumanNeedsHelp", "WarningReceived", "TaskRobot", "GlobalFail")
    assert m.actions == ("idle", "grasp", "cancel")
    assert_equal_models(m, load_model(ref / path, normalise=False))


def test_base_apomdp_default_and_names():
    assert library.base_apomdp().n_states == 12
    assert library.base_apomdp("simulation").n_states == 11
    with pytest.raises(ValueError, match="unknown name 'lab'"):
        library.base_apomdp("lab")
    with pytest.raises(ValueError, match="unknown study"):
        library.reactive_mdp("lab")


def test_builtin_returns_fresh_float64_arrays():
    a = library.user_study_apomdp()
    assert a.T.dtype == np.float64 and a.O.dtype == np.float64
    a.T[0, 0, 0] = 123.0
    assert library.user_study_apomdp().T[0, 0, 0] != 123.0


def test_transcription_is_reproducible(shared_dir):
    """Re-running tools/transcribe_models.py in memory gives the shipped JSON byte for byte."""
    spec = importlib.util.spec_from_file_location("transcribe_models", REPO / "tools" / "transcribe_models.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    texts = mod.transcribe(shared_dir)
    assert set(texts) == set(library.BUILTIN_MODELS.values())
    for fname, text in texts.items():
        assert (REPO / "fabric_jax" / "models" / "data" / fname).read_text(encoding="utf-8") == text, fname


def test_json_schema_round_trip_and_errors(tmp_path):
    m = library.user_study_apomdp()
    p = tmp_path / "m.json"
    library.write_model_json(m, p)
    assert_equal_models(m, library.read_model_json(p))
    d = json.loads(p.read_text())
    d["transitions"]["grasp"]["NeedsHelp"] = d["transitions"]["grasp"]["NeedsHelp"][:-1]
    with pytest.raises(ModelFormatError, match=r"'transitions\.grasp\.NeedsHelp'.*expected a list of 12 numbers"):
        library.model_from_dict(d, "m.json")
    d = json.loads(p.read_text())
    d["rewards"]["idle"]["Nowhere"] = 1.0
    with pytest.raises(ModelFormatError, match=r"unknown state 'Nowhere' in 'rewards\.idle'"):
        library.model_from_dict(d, "m.json")
    d = json.loads(p.read_text())
    d["transitions"]["idle"]["TaskHuman"][0] = 0.5  # row sums to 1.4
    with pytest.raises(ModelError, match=r"T\[a=idle, s=TaskHuman\]: row sums to 1.4"):
        library.model_from_dict(d, "m.json")


def test_rewards_on_action_next_state():
    m = library.user_study_apomdp()
    assert np.all(m.R == m.R[:, :1, :])
    assert m.R[m.action_index("grasp"), 0, m.state_index("GlobalSuccess")] == 12.0
    assert m.R[m.action_index("graspPlanning"), 3, m.state_index("MayBeTired")] == 9.0
