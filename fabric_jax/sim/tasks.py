"""Task rules and task-level configuration of the conveyor-belt collaboration.

A *task* is ``n_subtasks`` subtasks; each subtask brings one cube of a colour
(``colour_order[i]``) that belongs in one tray (``rules[task, i, colour]``).
A task ends when ``global_success`` subtasks succeeded (task success), when
``global_fail`` subtasks failed (task fail), or after ``n_subtasks`` subtasks
(success if ``global_success`` was reached, else fail). A subtask fails when its
cube lands in a wrong tray or runs off the belt unplaced; with ``give_up_fails``
also as soon as the human gives up on it (its MDP reaches GlobalFail). The physical
setup has no such rule (its tray sensors and the belt decide; the original's task
manager likewise ends a subtask only on a tray or the uninspected bin), so by default
a cube the human gave up on stays on the belt for the robot until it runs off.

The defaults are transcribed from the physical setup's ``IE_task_config.json``
(29 tasks, 3 colours, 3 trays, 10 subtasks, success at 7, fail at 3,
``same_action_timeout`` 3.0 s). The product ships them as code; it does not read
that file. ``load_task_config(path)`` reads a user's JSON in the same schema.

Indices are 0-based in code (colour 0 = red = ``object_1``, tray 0 = ``"1"``);
the JSON schema is 1-based.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "TaskConfig",
    "TaskConfigError",
    "DEFAULT_TASK_CONFIG",
    "default_task_config",
    "load_task_config",
    "task_config_from_dict",
]


class TaskConfigError(ValueError):
    """A task configuration is invalid; the message names the source and field."""


# Transcribed from IE_task_config.json: per task (subtask_type, rules) where
# rules is 10 space-separated triplets, the 1-based tray of (red, green, blue)
# for subtask 1..10.
_IE_RULES: dict[str, tuple[str, str]] = {
    "1": ("1_all_rules_same", "123 123 123 123 123 123 123 123 123 123"),
    "2": ("1_all_rules_same", "312 312 312 312 312 312 312 312 312 312"),
    "3": ("2_same_tray_order", "222 111 111 333 222 222 111 111 333 222"),
    "4": ("2_same_tray_order", "333 111 222 333 222 333 111 222 333 222"),
    "5": ("2_same_tray_order", "111 333 222 222 333 111 333 222 222 333"),
    "6": ("2_same_tray_order", "111 333 222 111 333 111 333 222 111 333"),
    "7": ("2_same_tray_order", "333 111 111 333 222 333 111 111 333 222"),
    "8": ("2_same_tray_order", "222 111 333 222 222 222 111 333 222 222"),
    "9": ("4_difficult_same_tray_order_color", "222 333 111 333 222 111 222 222 333 111"),
    "10": ("4_difficult_same_tray_order_color", "333 333 111 222 111 333 222 333 333 111"),
    "11": ("4_difficult_same_tray_order_color", "111 333 111 222 111 333 222 111 333 111"),
    "12": ("4_difficult_same_tray_order_color", "333 333 111 333 111 222 222 333 333 111"),
    "13": ("4_difficult_same_tray_order_color", "222 333 111 333 222 222 111 222 333 111"),
    "14": ("4_difficult_same_tray_order_color", "222 222 111 333 222 222 111 222 222 111"),
    "15": ("4_difficult_same_tray_order_color", "333 222 111 333 222 111 222 333 222 111"),
    "16": ("4_difficult_same_tray_order_color", "333 222 222 111 333 111 111 333 222 222"),
    "17": ("6_tray_order_6rules", "111 333 111 222 222 333 111 333 111 222"),
    "18": ("6_tray_order_6rules", "111 111 333 333 222 333 111 111 333 333"),
    "19": ("6_tray_order_6rules", "333 111 222 222 333 111 333 111 222 222"),
    "20": ("6_tray_order_6rules", "111 222 111 333 222 333 111 222 111 333"),
    "21": ("5_different_colours", "333 111 222 333 222 333 111 222 333 222"),
    "22": ("4_difficult_same_tray_order", "333 222 111 333 111 111 222 333 222 111"),
    "23": ("4_difficult_same_tray_order", "222 111 111 333 111 333 222 222 111 111"),
    "24": ("4_difficult_same_tray_order", "111 333 222 333 222 111 222 111 333 222"),
    "25": ("4_difficult_same_tray_order", "333 111 111 333 222 111 222 333 111 111"),
    "26": ("4_difficult_same_tray_order", "333 222 222 111 333 222 333 333 222 222"),
    "27": ("4_difficult_same_tray_order", "222 111 222 333 111 333 222 222 111 222"),
    "28": ("4_difficult_same_tray_order", "111 333 222 111 333 111 222 111 333 222"),
    "29": ("4_difficult_same_tray_order", "222 111 333 111 222 111 333 222 111 333"),
}
# IE config: red at subtasks 1,4,7,10; green at 2,6,8; blue at 3,5,9 (1-based).
_IE_COLOUR_ORDER = (0, 1, 2, 0, 2, 1, 0, 1, 2, 0)


def _ie_rules() -> tuple[tuple[tuple[int, ...], ...], ...]:
    return tuple(
        tuple(tuple(int(ch) - 1 for ch in trip) for trip in rules.split())
        for _, rules in _IE_RULES.values()
    )


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Task rules and terminal conditions (static Python config, validated).

    Times in seconds. ``rules[k][i][c]`` is the 0-based tray for a cube of
    colour ``c`` in subtask ``i`` of task ``k``; ``colour_order[i]`` the colour
    of subtask ``i``'s cube. ``decision_latency`` is the robot's time to decide
    (used by the trigger logic); ``decision_timer_period`` and ``task_max`` are
    carried over from the IE schema (``decision_timer_periode``, ``task_max``).
    ``give_up_fails``: a human giving up (GlobalFail) fails the subtask at once
    (default False: the cube waits on the belt; see the module docstring).
    """

    n_subtasks: int = 10
    global_success: int = 7
    global_fail: int = 3
    same_action_timeout: float = 3.0
    decision_latency: float = 0.2
    decision_timer_period: float = 20.0
    task_max: int = 7
    colours: tuple[str, ...] = ("red", "green", "blue")
    trays: tuple[str, ...] = ("1", "2", "3")
    colour_order: tuple[int, ...] = _IE_COLOUR_ORDER
    task_names: tuple[str, ...] = tuple(_IE_RULES)
    task_types: tuple[str, ...] = tuple(t for t, _ in _IE_RULES.values())
    rules: tuple[tuple[tuple[int, ...], ...], ...] = dataclasses.field(default_factory=_ie_rules)
    give_up_fails: bool = False

    def __post_init__(self):
        self.validate()

    # -- validation ---------------------------------------------------------
    def validate(self, source: str = "TaskConfig") -> None:
        """Raise ``TaskConfigError`` naming the first invalid field."""

        def bad(field: str, msg: str):
            raise TaskConfigError(f"{source}: field '{field}': {msg}")

        for f in ("n_subtasks", "global_success", "global_fail", "task_max"):
            v = getattr(self, f)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                bad(f, f"must be a positive integer, got {v!r}")
        for f in ("same_action_timeout", "decision_latency", "decision_timer_period"):
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
                bad(f, f"must be a finite time >= 0 s, got {v!r}")
        if not isinstance(self.give_up_fails, (bool, np.bool_)):
            bad("give_up_fails", f"must be a bool, got {self.give_up_fails!r}")
        if self.same_action_timeout <= 0:
            bad("same_action_timeout", f"must be > 0 s, got {self.same_action_timeout!r}")
        if self.global_success > self.n_subtasks:
            bad("global_success", f"{self.global_success} exceeds n_subtasks={self.n_subtasks}")
        if self.global_fail > self.n_subtasks:
            bad("global_fail", f"{self.global_fail} exceeds n_subtasks={self.n_subtasks}")
        if len(self.colours) < 1 or len(set(self.colours)) != len(self.colours):
            bad("colours", f"must be distinct names, got {self.colours!r}")
        if len(self.trays) < 1 or len(set(self.trays)) != len(self.trays):
            bad("trays", f"must be distinct names, got {self.trays!r}")
        if len(self.colour_order) != self.n_subtasks:
            bad("colour_order", f"has {len(self.colour_order)} entries, n_subtasks={self.n_subtasks}")
        for i, c in enumerate(self.colour_order):
            if not (isinstance(c, (int, np.integer)) and 0 <= c < len(self.colours)):
                bad(f"colour_order[{i}]", f"unknown colour index {c!r} (colours: {self.colours})")
        if len(self.rules) < 1:
            bad("rules", "needs at least one task")
        if len(self.task_names) != len(self.rules):
            bad("task_names", f"has {len(self.task_names)} names for {len(self.rules)} tasks")
        if len(self.task_types) != len(self.rules):
            bad("task_types", f"has {len(self.task_types)} entries for {len(self.rules)} tasks")
        for k, task in enumerate(self.rules):
            name = self.task_names[k]
            if len(task) != self.n_subtasks:
                bad(f"rules[{name}]", f"has {len(task)} subtasks, n_subtasks={self.n_subtasks}")
            for i, row in enumerate(task):
                if len(row) != len(self.colours):
                    bad(f"rules[{name}][{i}]", f"has {len(row)} colours, expected {len(self.colours)}")
                for c, tray in enumerate(row):
                    if not (isinstance(tray, (int, np.integer)) and 0 <= tray < len(self.trays)):
                        bad(f"rules[{name}][{i}][{self.colours[c]}]",
                            f"unknown tray index {tray!r} (trays: {self.trays})")

    # -- arrays for the jitted environment ----------------------------------
    @property
    def n_tasks(self) -> int:
        return len(self.rules)

    @property
    def n_colours(self) -> int:
        return len(self.colours)

    @property
    def n_trays(self) -> int:
        return len(self.trays)

    def rules_array(self) -> np.ndarray:
        """int32 ``(n_tasks, n_subtasks, n_colours)``: 0-based tray per colour."""
        return np.asarray(self.rules, dtype=np.int32)

    def correct_trays(self) -> np.ndarray:
        """int32 ``(n_tasks, n_subtasks)``: the correct tray of each subtask's cube."""
        r = self.rules_array()
        idx = np.asarray(self.colour_order, dtype=np.int32)
        return np.take_along_axis(r, idx[None, :, None], axis=2)[..., 0]

    def task_index(self, name: str) -> int:
        """0-based index of the task named ``name`` (the JSON key)."""
        try:
            return self.task_names.index(str(name))
        except ValueError:
            raise TaskConfigError(f"TaskConfig: field 'task_names': unknown task {name!r}") from None

    def replace(self, **changes: Any) -> "TaskConfig":
        return dataclasses.replace(self, **changes)


def default_task_config() -> TaskConfig:
    """The IE setup's rules and terminal conditions (see module doc)."""
    return TaskConfig()


DEFAULT_TASK_CONFIG = TaskConfig()


# -- the IE JSON schema --------------------------------------------------------

def _num(source: str, field: str, value: Any, kind=float):
    try:
        v = kind(float(value)) if kind is int else float(value)
    except (TypeError, ValueError):
        raise TaskConfigError(f"{source}: field '{field}': not a number: {value!r}") from None
    if kind is int and float(value) != int(float(value)):
        raise TaskConfigError(f"{source}: field '{field}': not an integer: {value!r}")
    return v


def task_config_from_dict(
    data: Mapping[str, Any],
    source: str = "<dict>",
    colours: Sequence[str] = ("red", "green", "blue"),
    decision_latency: float = 0.2,
) -> TaskConfig:
    """Parse a dict in the IE_task_config.json schema (``config`` + ``task``).

    ``object_<c>`` names colour ``c`` (1-based) of ``colours``; the per-colour
    order is ``<colour>_subtasks_order`` (1-based subtask numbers). Errors name
    ``source`` and the JSON path of the field.
    """
    if not isinstance(data, Mapping) or "config" not in data or "task" not in data:
        raise TaskConfigError(f"{source}: field '(root)': needs the keys 'config' and 'task'")
    cfg, tasks = data["config"], data["task"]
    if not isinstance(tasks, Mapping) or not tasks:
        raise TaskConfigError(f"{source}: field 'task': needs at least one task")
    gs = _num(source, "config.global_success", cfg.get("global_success", 7), int)
    gf = _num(source, "config.global_fail", cfg.get("global_fail", 3), int)
    sat = _num(source, "config.same_action_timeout", cfg.get("same_action_timeout", 3.0))
    dtp = _num(source, "config.decision_timer_periode", cfg.get("decision_timer_periode", 20.0))
    tmax = _num(source, "config.task_max", cfg.get("task_max", 7), int)
    if sat <= 0:
        raise TaskConfigError(f"{source}: field 'config.same_action_timeout': must be > 0 s, got {sat}")
    if dtp < 0:
        raise TaskConfigError(f"{source}: field 'config.decision_timer_periode': must be >= 0 s, got {dtp}")

    names = [str(k) for k in tasks]
    quantities = {
        k: _num(source, f"task.{k}.subtask_quantity", t.get("subtask_quantity"), int)
        for k, t in tasks.items()
    }
    n_sub = next(iter(quantities.values()))
    for k, q in quantities.items():
        if q != n_sub or q < 1:
            raise TaskConfigError(
                f"{source}: field 'task.{k}.subtask_quantity': {q} (every task needs the same "
                f"positive count, first task has {n_sub})")

    # colour order
    colour_order = [-1] * n_sub
    for key, val in cfg.items():
        if not key.endswith("_subtasks_order"):
            continue
        cname = key[: -len("_subtasks_order")]
        if cname not in colours:
            raise TaskConfigError(f"{source}: field 'config.{key}': unknown colour {cname!r} (colours: {list(colours)})")
        c = list(colours).index(cname)
        for s in val:
            i = _num(source, f"config.{key}", s, int) - 1
            if not 0 <= i < n_sub:
                raise TaskConfigError(f"{source}: field 'config.{key}': subtask {s!r} outside 1..{n_sub}")
            if colour_order[i] != -1:
                raise TaskConfigError(f"{source}: field 'config.{key}': subtask {s!r} already has a colour")
            colour_order[i] = c
    if any(c == -1 for c in colour_order):
        missing = [i + 1 for i, c in enumerate(colour_order) if c == -1]
        raise TaskConfigError(f"{source}: field 'config.<colour>_subtasks_order': subtasks {missing} have no colour")

    # trays: the names used anywhere, sorted numerically when possible
    tray_names: set[str] = set()
    parsed = []
    types = []
    for k, t in tasks.items():
        st = t.get("subtask")
        if not isinstance(st, Mapping):
            raise TaskConfigError(f"{source}: field 'task.{k}.subtask': missing or not an object")
        types.append(str(t.get("subtask_type", "")))
        rows = []
        for i in range(n_sub):
            key = "all" if "all" in st else str(i + 1)
            if key not in st:
                raise TaskConfigError(f"{source}: field 'task.{k}.subtask.{i + 1}': missing")
            row = st[key]
            for obj in row:
                if not (obj.startswith("object_") and obj[7:].isdigit() and 1 <= int(obj[7:]) <= len(colours)):
                    raise TaskConfigError(
                        f"{source}: field 'task.{k}.subtask.{key}.{obj}': unknown colour "
                        f"(expected object_1..object_{len(colours)})")
            trip = []
            for c in range(len(colours)):
                obj = f"object_{c + 1}"
                if obj not in row or "tray" not in row[obj]:
                    raise TaskConfigError(f"{source}: field 'task.{k}.subtask.{key}.{obj}.tray': missing")
                tray = str(row[obj]["tray"])
                tray_names.add(tray)
                trip.append(tray)
            rows.append(trip)
        parsed.append(rows)
    trays = sorted(tray_names, key=lambda s: (not s.isdigit(), int(s) if s.isdigit() else 0, s))
    rules = tuple(tuple(tuple(trays.index(x) for x in trip) for trip in rows) for rows in parsed)
    try:
        return TaskConfig(
            n_subtasks=n_sub, global_success=gs, global_fail=gf, same_action_timeout=sat,
            decision_latency=decision_latency, decision_timer_period=dtp, task_max=tmax,
            colours=tuple(colours), trays=tuple(trays), colour_order=tuple(colour_order),
            task_names=tuple(names), task_types=tuple(types), rules=rules,
        )
    except TaskConfigError as e:
        raise TaskConfigError(str(e).replace("TaskConfig:", f"{source}:", 1)) from None


def load_task_config(path: str | Path, **kwargs: Any) -> TaskConfig:
    """Read a task config JSON file in the IE schema (see ``task_config_from_dict``)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise TaskConfigError(f"{path}: line {e.lineno}: invalid JSON: {e.msg}") from None
    return task_config_from_dict(data, source=str(path), **kwargs)
