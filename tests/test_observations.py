"""Observation coding: exhaustive over all 512 codes, numpy and jax, jit and vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.models import observations as ob

ALL = np.arange(ob.N_CODES, dtype=np.int32)


def vec(**on):
    """A (9,) boolean observable vector with the named observables on."""
    unknown = set(on) - set(ob.OBSERVABLES)
    assert not unknown, unknown
    return np.array([bool(on.get(n, False)) for n in ob.OBSERVABLES])


def cls(name, model="user_study"):
    return ob.class_names(model).index(name)


def test_observables_order_and_counts():
    assert ob.OBSERVABLES == (
        "human_detected", "looking_around", "grasp_attempt", "warning", "idle",
        "task_success", "task_fail", "subtask_success", "subtask_fail",
    )
    assert ob.N_CODES == 512
    assert len(ob.class_names("user_study")) == 14
    assert len(ob.class_names("simulation")) == 12
    assert ob.model_for_n_obs(14) == "user_study" and ob.model_for_n_obs(12) == "simulation"


def test_encode_bit_i_is_observable_i():
    for i in range(ob.N_OBSERVABLES):
        v = np.zeros(9, bool)
        v[i] = True
        assert int(ob.encode(v)) == 1 << i


def test_round_trip_all_codes_numpy_and_jax():
    bits = ob.decode(ALL)
    assert bits.shape == (512, 9) and bits.dtype == bool
    np.testing.assert_array_equal(ob.encode(bits), ALL)
    jbits = ob.decode(jnp.asarray(ALL))
    assert isinstance(jbits, jax.Array)
    np.testing.assert_array_equal(np.asarray(jbits), bits)
    np.testing.assert_array_equal(np.asarray(ob.encode(jbits)), ALL)
    # all 512 decoded vectors are distinct
    assert len({tuple(r) for r in bits}) == 512


@pytest.mark.parametrize("model,n", [("user_study", 14), ("simulation", 12)])
def test_every_code_maps_to_a_valid_class_and_every_class_is_used(model, n):
    c = ob.code_to_class(ALL, model)
    assert c.dtype == np.int32 and c.shape == (512,)
    assert c.min() >= 0 and c.max() < n
    assert set(np.unique(c)) == set(range(n))
    np.testing.assert_array_equal(np.asarray(ob.code_to_class(jnp.asarray(ALL), model)), c)
    np.testing.assert_array_equal(ob.code_to_class(ALL, n), c)


def test_documented_priority_rules_hold_on_all_codes():
    bits = ob.decode(ALL)
    on = {n: bits[:, i] for i, n in enumerate(ob.OBSERVABLES)}
    us = ob.code_to_class(ALL, "user_study")
    sim = ob.code_to_class(ALL, "simulation")
    # task fail dominates everything
    assert np.all(us[on["task_fail"]] == cls("task_fail"))
    assert np.all(sim[on["task_fail"]] == cls("task_fail"))
    # task success (no fail): warning > idle-without-grasp > success
    ts = on["task_success"] & ~on["task_fail"]
    assert np.all(us[ts & on["warning"]] == cls("warning"))
    assert np.all(us[ts & ~on["warning"] & on["idle"] & ~on["grasp_attempt"]] == cls("task_success_idle"))
    assert np.all(us[ts & ~on["warning"] & ~(on["idle"] & ~on["grasp_attempt"])] == cls("task_success"))
    # subtask bits only matter without a task outcome, only in the user-study model
    open_ = ~on["task_success"] & ~on["task_fail"]
    assert np.all(us[open_ & on["subtask_fail"]] == cls("subtask_fail"))
    assert np.all(us[open_ & on["subtask_success"] & ~on["subtask_fail"]] == cls("subtask_success"))
    # the simulation model ignores the subtask bits: flipping them never changes the class
    sub_mask = (1 << ob.OBSERVABLES.index("subtask_success")) | (1 << ob.OBSERVABLES.index("subtask_fail"))
    np.testing.assert_array_equal(sim, sim[ALL & ~sub_mask])
    # without outcome / subtask bits the user-study and simulation tables agree
    plain = open_ & ~on["subtask_success"] & ~on["subtask_fail"]
    np.testing.assert_array_equal(us[plain], sim[plain])
    # gaze is ignored when the human is not detected
    la = 1 << ob.OBSERVABLES.index("looking_around")
    nd = ~on["human_detected"]
    np.testing.assert_array_equal(us[ALL[nd]], us[ALL[nd] ^ la])


@pytest.mark.parametrize(
    "on,name",
    [
        ({}, "not_detected"),
        ({"looking_around": True}, "not_detected"),
        ({"human_detected": True, "looking_around": True}, "detected_looking_around"),
        ({"human_detected": True}, "detected_attentive"),
        ({"human_detected": True, "looking_around": True, "grasp_attempt": True}, "grasp_attempt_looking_around"),
        ({"human_detected": True, "grasp_attempt": True}, "grasp_attempt_attentive"),
        ({"human_detected": True, "task_success": True}, "task_success"),
        ({"task_success": True}, "task_success"),
        ({"human_detected": True, "grasp_attempt": True, "task_success": True}, "task_success"),
        ({"human_detected": True, "warning": True}, "warning"),
        ({"warning": True}, "warning"),
        ({"human_detected": True, "warning": True, "task_success": True}, "warning"),
        ({"human_detected": True, "warning": True, "grasp_attempt": True}, "warning"),
        ({"idle": True}, "idle_not_detected"),
        ({"human_detected": True, "looking_around": True, "idle": True}, "idle_looking_around"),
        ({"human_detected": True, "idle": True}, "idle_attentive"),
        ({"human_detected": True, "idle": True, "task_success": True}, "task_success_idle"),
        ({"idle": True, "task_success": True}, "task_success_idle"),
        ({"task_fail": True}, "task_fail"),
        ({"human_detected": True, "warning": True, "idle": True, "task_fail": True, "task_success": True}, "task_fail"),
        ({"human_detected": True, "grasp_attempt": True, "subtask_success": True}, "subtask_success"),
        ({"subtask_fail": True}, "subtask_fail"),
        ({"subtask_fail": True, "subtask_success": True, "warning": True}, "subtask_fail"),
        ({"subtask_success": True, "task_success": True}, "task_success"),
        ({"human_detected": True, "grasp_attempt": True, "idle": True}, "grasp_attempt_attentive"),
    ],
)
def test_class_semantics_spot_checks(on, name):
    assert int(ob.obs_to_class(vec(**on), "user_study")) == cls(name)


def test_simulation_model_maps_subtask_outcomes_by_the_other_observables():
    v = vec(human_detected=True, grasp_attempt=True, subtask_success=True)
    assert int(ob.obs_to_class(v, "simulation")) == cls("grasp_attempt_attentive", "simulation")
    assert int(ob.obs_to_class(vec(subtask_fail=True), "simulation")) == cls("not_detected", "simulation")


def test_class_table_agrees_with_the_reference_observation_table(reference_dir):
    """The classes the user-study model emits most for its clear-cut states match their names."""
    import re

    text = (reference_dir / "robot_models/user_study/exp1_proactive.pomdpx").read_text(encoding="latin-1")
    block = re.search(r"<ObsFunction>.*?<ProbTable>(.*?)</ProbTable>", text, re.S).group(1)
    O = np.array([[float(x) for x in line.split()] for line in block.strip().splitlines()])
    assert O.shape == (12, 14)
    states = ["TaskHuman", "MayNotBeCapable", "MayBeTired", "NoFocus", "NeedsToBeReminded", "NeedsHelp",
              "NotWantHelp", "WarningReceived", "GlobalSuccess", "GlobalFail", "TaskRobot", "HumanDoingOk"]
    top = {s: ob.class_names("user_study")[int(np.argmax(O[i]))] for i, s in enumerate(states)}
    assert top["WarningReceived"] == "warning"
    assert top["GlobalFail"] == "task_fail"
    assert top["GlobalSuccess"] in ("task_success", "task_success_idle")
    assert top["HumanDoingOk"] == "subtask_success"
    assert top["MayNotBeCapable"] == "subtask_fail"
    assert top["TaskRobot"] in ("not_detected", "idle_not_detected")
    assert top["NoFocus"] in ("detected_looking_around", "idle_looking_around")


def test_works_under_jit_and_vmap_with_leading_shapes():
    bits = jnp.asarray(ob.decode(ALL).reshape(8, 64, 9))
    f = jax.jit(lambda b: (ob.encode(b), ob.obs_to_class(b, "user_study"), ob.abps_code6(b)))
    code, c, c6 = f(bits)
    assert code.shape == (8, 64) and c.shape == (8, 64) and c6.shape == (8, 64)
    np.testing.assert_array_equal(np.asarray(code).ravel(), ALL)
    np.testing.assert_array_equal(np.asarray(c).ravel(), ob.CODE_TO_CLASS_USER_STUDY)
    np.testing.assert_array_equal(np.asarray(c6).ravel(), ob.CODE9_TO_CODE6)
    g = jax.vmap(lambda k: ob.code_to_class(k, "simulation"))
    np.testing.assert_array_equal(np.asarray(g(jnp.asarray(ALL))), ob.CODE_TO_CLASS_SIMULATION)


def test_abps_code6_bit_order():
    assert ob.ABPS_BITS == ("human_detected", "looking_around", "grasped_successfully", "grasp_failed", "warning", "idle")
    cases = [
        (vec(human_detected=True), 1),
        (vec(looking_around=True), 2),
        (vec(grasp_attempt=True), 4),
        (vec(grasp_attempt=True, subtask_fail=True), 8),
        (vec(grasp_attempt=True, task_fail=True), 8),
        (vec(warning=True), 16),
        (vec(idle=True), 32),
        (vec(subtask_fail=True), 0),
        (vec(task_success=True, subtask_success=True), 0),
        (vec(human_detected=True, grasp_attempt=True, subtask_success=True), 1 + 4),
        (vec(human_detected=True, idle=True), 33),
    ]
    for v, want in cases:
        assert int(ob.abps_code6(v)) == want, (v, want)
        assert int(ob.abps_code6(ob.encode(v))) == want


def test_abps_code6_exhaustive_definition():
    bits = ob.decode(ALL)
    on = {n: bits[:, i] for i, n in enumerate(ob.OBSERVABLES)}
    failed = on["subtask_fail"] | on["task_fail"]
    want = np.stack([on["human_detected"], on["looking_around"], on["grasp_attempt"] & ~failed,
                     on["grasp_attempt"] & failed, on["warning"], on["idle"]], -1)
    c6 = ob.abps_code6(ALL)
    assert c6.min() >= 0 and c6.max() < 64
    np.testing.assert_array_equal(ob.abps_decode6(c6), want)
    np.testing.assert_array_equal(ob.abps_code6(bits), c6)
    # grasped-successfully and grasp-failed are never both set
    assert not np.any(want[:, 2] & want[:, 3])


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="out of range"):
        ob.code_to_class(np.array([0, 512]))
    with pytest.raises(ValueError, match="out of range"):
        ob.decode(-1)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 9\)"):
        ob.encode(np.zeros((3, 7), bool))
    with pytest.raises(ValueError, match="unknown observation model"):
        ob.code_to_class(0, "nope")
    with pytest.raises(ValueError, match="no observation mapping with 13"):
        ob.class_names(13)
    with pytest.raises(TypeError, match="integer codes"):
        ob.code_to_class(np.array([1.5]))


def test_out_of_range_codes_under_jit_give_minus_one():
    f = jax.jit(lambda c: ob.code_to_class(c))
    np.testing.assert_array_equal(np.asarray(f(jnp.array([3, 600, -2]))), [ob.CODE_TO_CLASS_USER_STUDY[3], -1, -1])


def test_tables_are_read_only():
    with pytest.raises(ValueError):
        ob.CODE_TO_CLASS_USER_STUDY[0] = 3
