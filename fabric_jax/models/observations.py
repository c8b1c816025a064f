"""Observation coding: 9 boolean observables <-> 9-bit code <-> A-POMDP observation class, and the ABPS 6-bit code.

The observables (sigma) are what sensing produces at each decision step and what
ABPS sees; the *class* is the POMDP observation alphabet. Everything here is a
table lookup on constant arrays, vectorised over any leading shape, and works on
numpy inputs (returns numpy) and jax inputs (returns jax, also under jit/vmap).

Raw 9-bit code
--------------
``code = sum_i obs[i] << i`` with bit ``i`` = ``OBSERVABLES[i]``:

====  ===================  =====================================================
bit   observable           meaning
====  ===================  =====================================================
0     human_detected       the human is in the workplace (O3 of the diagram)
1     looking_around       head gesture "looking around" (O4); only meaningful if detected
2     grasp_attempt        the human is reaching out to grasp (O5)
3     warning              stop gesture towards the robot (O6)
4     idle                 the human is inactive (O7)
5     task_success         the task ended in global success (O1)
6     task_fail            the task ended in global failure (O2)
7     subtask_success      the current cube was placed in the right tray
8     subtask_fail         the current cube was lost / put in a wrong tray
====  ===================  =====================================================

Observation classes
-------------------
Provenance: learned from the original implementation (cangorur/human_robot_collaboration,
``ObservationAgent.cpp`` for the simulation model and ``ObservationAgent_IExperiment.cpp``
for the user-study model). There, 7 observables (not-looking-around, detected, grasp,
task success, warning, idle, task fail) were packed into a raw code, a list of
raw codes was mapped to each class, and every raw code *not* listed was mapped to
"the previous observation" (a stateful fallback). The user-study version checked
a subtask status (success / fail) first, giving classes 12 and 13.

This module keeps the original's class meanings and its assignment for every
combination the original listed explicitly, and replaces the stateful fallback
by a stateless priority order, so the mapping is total over all 512 codes:

1. ``task_fail``                      -> ``task_fail`` (11)         [fail dominates]
2. ``task_success`` and ``warning``   -> ``warning`` (6)            [orig. raw code 27]
3. ``task_success`` and ``idle`` and not ``grasp_attempt`` -> ``task_success_idle`` (10)
4. ``task_success``                   -> ``task_success`` (5)
5. user-study model only: ``subtask_fail`` -> ``subtask_fail`` (13);
   else ``subtask_success`` -> ``subtask_success`` (12)
   (fail wins if both are set; the simulation model ignores both bits)
6. ``warning``                        -> ``warning`` (6)            [warning beats grasp/idle]
7. not ``human_detected``: ``idle`` -> ``idle_not_detected`` (7), else ``not_detected`` (0)
   (gaze and grasp bits are ignored when the human is not detected)
8. ``grasp_attempt``: ``looking_around`` -> 3, else 4               [grasp beats idle]
9. ``idle``: ``looking_around`` -> 8, else 9
10. otherwise: ``looking_around`` -> 1, else 2

Class table (user-study model: 14 classes, 0..13; simulation model: 12 classes, 0..11):

=====  ==============================  =================================================
class  name                            observables (after the priorities above)
=====  ==============================  =================================================
0      not_detected                    human not detected, not idle
1      detected_looking_around         detected, looking around, no action
2      detected_attentive              detected, not looking around, no action
3      grasp_attempt_looking_around    detected, grasp attempt, looking around
4      grasp_attempt_attentive         detected, grasp attempt, not looking around
5      task_success                    task success (no warning; not idle-only)
6      warning                         warning (with or without task success)
7      idle_not_detected               idle, human not detected
8      idle_looking_around             idle, detected, looking around
9      idle_attentive                  idle, detected, not looking around
10     task_success_idle               task success while idle (no grasp)
11     task_fail                       task fail (anything else ignored)
12     subtask_success                 subtask success (user-study model only)
13     subtask_fail                    subtask fail (user-study model only)
=====  ==============================  =================================================

Known deviations from the original (all in combinations it left stateful or
treated inconsistently): raw codes 24-26 (success + warning without the
attentive-and-detected bits) gave "success" there and give "warning" here;
raw 41 (success + idle, not detected, "attentive") gave "success" there and
gives ``task_success_idle`` here, like raw 40.

ABPS 6-bit code
---------------
Bit ``i`` is, in order (reference README): human detected, looking around,
grasped successfully, grasp failed, warning, idle. The original derived
"grasped successfully" as grasp-attempt and not grasp-failed, with "grasp failed"
reported by the human simulator. The 9 observables have no separate grasp-failed
flag, so here the outcome comes from the failure bits of the same step:

- grasped successfully = ``grasp_attempt and not (subtask_fail or task_fail)``
- grasp failed         = ``grasp_attempt and (subtask_fail or task_fail)``

so at most one of bits 2 and 3 is set, as in the original.

The simulator knows the grasp's outcome itself (the human's MDP moving to FailedToGrasp, or
the physics' failed grip), as the original's human simulator did: ``abps_code6_sensed(obs,
grasp_failed)`` uses that flag for bits 2 and 3 (grasped successfully = sensed grasp attempt
and not failed; grasp failed = sensed grasp attempt and failed). The rollouts log this code.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax.vocab import ABPS_BITS, N_ABPS_BITS, N_OBSERVABLES, OBSERVABLES

__all__ = [
    "OBSERVABLES",
    "N_OBSERVABLES",
    "N_CODES",
    "ABPS_BITS",
    "N_ABPS_CODES",
    "MODELS",
    "CLASS_NAMES_USER_STUDY",
    "CLASS_NAMES_SIMULATION",
    "CODE_TO_CLASS_USER_STUDY",
    "CODE_TO_CLASS_SIMULATION",
    "CODE9_TO_CODE6",
    "encode",
    "decode",
    "code_to_class",
    "obs_to_class",
    "class_names",
    "model_for_n_obs",
    "abps_code6",
    "abps_code6_sensed",
    "abps_decode6",
]

N_CODES = 1 << N_OBSERVABLES  # 512
N_ABPS_CODES = 1 << N_ABPS_BITS  # 64

CLASS_NAMES_USER_STUDY: tuple[str, ...] = (
    "not_detected",
    "detected_looking_around",
    "detected_attentive",
    "grasp_attempt_looking_around",
    "grasp_attempt_attentive",
    "task_success",
    "warning",
    "idle_not_detected",
    "idle_looking_around",
    "idle_attentive",
    "task_success_idle",
    "task_fail",
    "subtask_success",
    "subtask_fail",
)
CLASS_NAMES_SIMULATION: tuple[str, ...] = CLASS_NAMES_USER_STUDY[:12]

MODELS = ("user_study", "simulation")
_NAMES = {"user_study": CLASS_NAMES_USER_STUDY, "simulation": CLASS_NAMES_SIMULATION}

_BIT = {name: i for i, name in enumerate(OBSERVABLES)}


def _classify(code: int, subtask_classes: bool) -> int:
    """The priority rules of the module docstring, for one 9-bit code."""
    on = {name: bool((code >> i) & 1) for name, i in _BIT.items()}
    c = CLASS_NAMES_USER_STUDY.index
    if on["task_fail"]:
        return c("task_fail")
    if on["task_success"]:
        if on["warning"]:
            return c("warning")
        if on["idle"] and not on["grasp_attempt"]:
            return c("task_success_idle")
        return c("task_success")
    if subtask_classes:
        if on["subtask_fail"]:
            return c("subtask_fail")
        if on["subtask_success"]:
            return c("subtask_success")
    if on["warning"]:
        return c("warning")
    if not on["human_detected"]:
        return c("idle_not_detected") if on["idle"] else c("not_detected")
    la = on["looking_around"]
    if on["grasp_attempt"]:
        return c("grasp_attempt_looking_around") if la else c("grasp_attempt_attentive")
    if on["idle"]:
        return c("idle_looking_around") if la else c("idle_attentive")
    return c("detected_looking_around") if la else c("detected_attentive")


def _code6(code: int) -> int:
    on = {name: bool((code >> i) & 1) for name, i in _BIT.items()}
    failed = on["subtask_fail"] or on["task_fail"]
    bits = (
        on["human_detected"],
        on["looking_around"],
        on["grasp_attempt"] and not failed,
        on["grasp_attempt"] and failed,
        on["warning"],
        on["idle"],
    )
    return sum(int(b) << i for i, b in enumerate(bits))


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


#: (512,) int32: 9-bit code -> class of the user-study model (14 classes).
CODE_TO_CLASS_USER_STUDY = _frozen(np.array([_classify(k, True) for k in range(N_CODES)], np.int32))
#: (512,) int32: 9-bit code -> class of the simulation model (12 classes).
CODE_TO_CLASS_SIMULATION = _frozen(np.array([_classify(k, False) for k in range(N_CODES)], np.int32))
#: (512,) int32: 9-bit code -> ABPS 6-bit code.
CODE9_TO_CODE6 = _frozen(np.array([_code6(k) for k in range(N_CODES)], np.int32))

_TABLES = {"user_study": CODE_TO_CLASS_USER_STUDY, "simulation": CODE_TO_CLASS_SIMULATION}
_SHIFTS9 = _frozen(np.arange(N_OBSERVABLES, dtype=np.int32))
_SHIFTS6 = _frozen(np.arange(len(ABPS_BITS), dtype=np.int32))


# --------------------------------------------------------------------------- helpers


def _is_jax(x: Any) -> bool:
    return isinstance(x, jax.Array)


def _is_traced(x: Any) -> bool:
    return isinstance(x, jax.core.Tracer)


def _model_key(model: str | int) -> str:
    if isinstance(model, (int, np.integer)) and not isinstance(model, bool):
        return model_for_n_obs(int(model))
    if model not in _TABLES:
        raise ValueError(f"unknown observation model {model!r}; expected one of {MODELS} or a class count (12, 14)")
    return model


def _check_codes(code, n: int, what: str) -> None:
    """Raise for concrete codes outside [0, n); traced codes are not checkable."""
    if _is_traced(code):
        return
    arr = np.asarray(code)
    if not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{what}: expected integer codes, got dtype {arr.dtype}")
    bad = (arr < 0) | (arr >= n)
    if np.any(bad):
        first = arr[bad].ravel()[0]
        raise ValueError(f"{what}: code {int(first)} out of range [0, {n}) ({int(bad.sum())} bad entries)")


def _lookup(table: np.ndarray, code):
    """table[code]; invalid traced codes give -1 (they cannot raise under jit)."""
    if _is_jax(code):
        c = jnp.asarray(code, jnp.int32)
        ok = (c >= 0) & (c < table.shape[0])
        return jnp.where(ok, jnp.asarray(table)[jnp.clip(c, 0, table.shape[0] - 1)], -1).astype(jnp.int32)
    return table[np.asarray(code)]


def _check_bool_vec(obs, n: int, what: str) -> None:
    if np.ndim(obs) < 1 or np.shape(obs)[-1] != n:
        raise ValueError(f"{what}: expected a boolean array of shape (..., {n}), got shape {np.shape(obs)}")


# --------------------------------------------------------------------------- API


def encode(obs_bool):
    """(..., 9) booleans (OBSERVABLES order) -> (...,) int32 code, bit i = observable i."""
    _check_bool_vec(obs_bool, N_OBSERVABLES, "encode")
    xp = jnp if _is_jax(obs_bool) else np
    bits = xp.asarray(obs_bool).astype(bool).astype(np.int32)
    return xp.sum(bits << xp.asarray(_SHIFTS9), axis=-1).astype(np.int32)


def decode(code):
    """(...,) int code in [0, 512) -> (..., 9) bool, in OBSERVABLES order."""
    _check_codes(code, N_CODES, "decode")
    xp = jnp if _is_jax(code) else np
    c = xp.asarray(code).astype(np.int32)
    return ((c[..., None] >> xp.asarray(_SHIFTS9)) & 1).astype(bool)


def code_to_class(code, model: str | int = "user_study"):
    """(...,) 9-bit code -> (...,) int32 observation class of ``model`` (see the class table)."""
    key = _model_key(model)
    _check_codes(code, N_CODES, "code_to_class")
    return _lookup(_TABLES[key], code)


def obs_to_class(obs_bool, model: str | int = "user_study"):
    """(..., 9) booleans -> (...,) int32 observation class of ``model``."""
    return code_to_class(encode(obs_bool), model)


def class_names(model: str | int = "user_study") -> tuple[str, ...]:
    """Names of the observation classes of ``model``, indexed by class."""
    return _NAMES[_model_key(model)]


def model_for_n_obs(n_obs: int) -> str:
    """The observation model with ``n_obs`` classes: 14 -> "user_study", 12 -> "simulation"."""
    for key, names in _NAMES.items():
        if len(names) == n_obs:
            return key
    raise ValueError(f"no observation mapping with {n_obs} classes (known: 14 user_study, 12 simulation)")


def abps_code6(x):
    """ABPS 6-bit per-step code in [0, 64), bit order ``ABPS_BITS``.

    ``x``: boolean observables (..., 9), or integer 9-bit codes (...,). A boolean
    dtype selects the first reading, an integer dtype the second.
    """
    dtype = x.dtype if _is_jax(x) else np.asarray(x).dtype
    if dtype == bool:
        x = encode(x)
    else:
        _check_codes(x, N_CODES, "abps_code6")
    return _lookup(CODE9_TO_CODE6, x)


def abps_code6_sensed(obs_bool, grasp_failed):
    """ABPS 6-bit code from the sensed observables (..., 9) and the grasp's true outcome (...,).

    Bits in ``ABPS_BITS`` order: human detected, looking around, grasp attempt and not
    ``grasp_failed``, grasp attempt and ``grasp_failed``, warning, idle. numpy or jax.
    """
    _check_bool_vec(obs_bool, N_OBSERVABLES, "abps_code6_sensed")
    xp = jnp if (_is_jax(obs_bool) or _is_jax(grasp_failed)) else np
    o = xp.asarray(obs_bool).astype(bool)
    gf = xp.asarray(grasp_failed).astype(bool)
    grasp = o[..., 2]
    bits = (o[..., 0], o[..., 1], grasp & ~gf, grasp & gf, o[..., 3], o[..., 4])
    return sum(b.astype(np.int32) << i for i, b in enumerate(bits)).astype(np.int32)


def abps_decode6(code6):
    """(...,) int code in [0, 64) -> (..., 6) bool, in ABPS_BITS order."""
    _check_codes(code6, N_ABPS_CODES, "abps_decode6")
    xp = jnp if _is_jax(code6) else np
    c = xp.asarray(code6).astype(np.int32)
    return ((c[..., None] >> xp.asarray(_SHIFTS6)) & 1).astype(bool)
