"""The Foxglove view shared by the runtime's ``--record`` and the simulator's recordings (JAX-free, stdlib only).

Both writers put the same messages on the same topics with the same JSON schemas, so a lab
session and its simulated twin open in one layout (``layout()``, written beside every recording
as ``<name>.layout.json`` by ``write_layout``):

- ``/fabric/view/state_belief``: the robot's belief over the A-POMDP states, as an array
  (``belief``, for a Plot in index mode: one bar per state) and as named rows
  (``named``: [{state, p}], for a Table), the most likely state and, in simulation, the true one;
- ``/fabric/view/type_belief``: the belief over the human types after a task, the most likely
  type and the true type (simulation; ``null`` in the lab), the belief on the true type;
- ``/fabric/view/timeline``: the robot's action and the library policy at every decision (a
  State Transitions panel draws them over time);
- ``/fabric/view/scene``: the conveyor scene as ``foxglove.SceneUpdate`` geometry (table, belt,
  bin, trays, pick zone; the cube, hand, head and effector where poses are known), drawn by the
  3D panel.

Log times are nanoseconds since the Unix epoch: ``start_time`` (the recording's wall-clock start)
plus the message's own ``t`` (s), so Foxglove shows the real date rather than 1970.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Mapping, Sequence

__all__ = ["VIEW_TOPICS", "VIEW_SCHEMAS", "DEFAULT_GEOMETRY", "log_time_ns", "state_belief_message",
           "type_belief_message", "timeline_message", "scene_message", "layout", "write_layout", "layout_path"]

VIEW_TOPICS = {"state_belief": "/fabric/view/state_belief", "type_belief": "/fabric/view/type_belief",
               "timeline": "/fabric/view/timeline", "scene": "/fabric/view/scene"}

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_NUMS = {"type": "array", "items": _NUM}
_STRS = {"type": "array", "items": _STR}
_OPT_STR = {"type": ["string", "null"]}
_OPT_INT = {"type": ["integer", "null"]}
_OPT_NUM = {"type": ["number", "null"]}
_VEC3 = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_QUAT = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}}
_TIME = {"type": "object", "properties": {"sec": _INT, "nsec": _INT}}
_COLOR = {"type": "object", "properties": {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_PRIM = {"type": "object", "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR}}
_TEXT = {"type": "object", "properties": {"pose": _POSE, "billboard": {"type": "boolean"}, "font_size": _NUM,
                                          "scale_invariant": {"type": "boolean"}, "color": _COLOR, "text": _STR}}
_KEY = {"t": _NUM, "pair": _INT, "task": _OPT_INT, "step": _OPT_INT}

VIEW_SCHEMAS = {
    "state_belief": {"title": "fabric.view.StateBelief", "type": "object", "properties": {
        **_KEY, "belief": _NUMS, "states": _STRS,
        "named": {"type": "array", "items": {"type": "object", "properties": {"state": _STR, "p": _NUM}}},
        "most_likely": _STR, "true_state": _OPT_STR}, "required": ["t", "belief", "states", "named"]},
    "type_belief": {"title": "fabric.view.TypeBelief", "type": "object", "properties": {
        **_KEY, "belief": _NUMS, "types": _STRS, "most_likely": _OPT_STR, "most_likely_index": _OPT_INT,
        "true_type": _OPT_STR, "true_type_index": _OPT_INT, "belief_true": _OPT_NUM},
        "required": ["t", "belief", "types"]},
    "timeline": {"title": "fabric.view.Timeline", "type": "object", "properties": {
        **_KEY, "action": _STR, "action_index": _INT, "policy": _OPT_STR, "policy_index": _OPT_INT},
        "required": ["t", "action"]},
    # the published Foxglove schema (the subset used here), so the 3D panel draws it
    "scene": {"title": "foxglove.SceneUpdate", "type": "object", "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "frame_id": _STR, "id": _STR, "lifetime": _TIME,
            "frame_locked": {"type": "boolean"}, "cubes": {"type": "array", "items": _PRIM},
            "spheres": {"type": "array", "items": _PRIM}, "texts": {"type": "array", "items": _TEXT}}}}}},
}
SCHEMA_NAMES = {k: v["title"] for k, v in VIEW_SCHEMAS.items()}

#: the conveyor scene's geometry (m), ``fabric_jax.sim.scene.SceneConfig()``'s defaults (a test keeps them equal)
DEFAULT_GEOMETRY = {"belt_start": -0.8, "belt_end": 0.6, "belt_half_width": 0.1, "stop_x": 0.0,
                    "pick_half_length": 0.15, "bin_length": 0.3, "cube_half": 0.025,
                    "tray_x": (-0.3, 0.0, 0.3), "tray_y": 0.3, "tray_half": 0.08,
                    "hand_rest": (0.0, -0.40, 0.10), "head_pos": (0.0, -0.60, 0.45), "ee_home": (0.0, 0.55, 0.30)}
BODIES = ("cube", "hand", "head", "effector")


def log_time_ns(start_time: float, t: float | None) -> int:
    """MCAP log time (ns since the epoch) of a message at ``t`` s after ``start_time`` (s since the epoch)."""
    ns = int(round((float(start_time) + (float(t) if t is not None else 0.0)) * 1e9))
    return min(2**64 - 1, max(0, ns))


def now() -> float:
    """The wall clock (s since the epoch): a recording's default start time."""
    return time.time()


def _names(given: Sequence[str] | None, n: int, prefix: str) -> list[str]:
    if given is not None and len(given) == n:
        return [str(x) for x in given]
    return [f"{prefix} {i}" for i in range(n)]


def state_belief_message(t: float, belief: Sequence[float], states: Sequence[str] | None = None,
                         true_state: int | None = None, pair: int = 0, task=None, step=None) -> dict:
    """A ``/fabric/view/state_belief`` message; ``states`` default to "state i" when their count differs."""
    b = [float(x) for x in belief]
    names = _names(states, len(b), "state")
    best = max(range(len(b)), key=b.__getitem__) if b else 0
    return {"t": float(t), "pair": int(pair), "task": task, "step": step, "belief": b, "states": names,
            "named": [{"state": s, "p": p} for s, p in zip(names, b)], "most_likely": names[best] if b else "",
            "true_state": (names[true_state] if true_state is not None and 0 <= true_state < len(names) else None)}


def type_belief_message(t: float, belief: Sequence[float], types: Sequence[str] | None = None,
                        true_type: int | None = None, pair: int = 0, task=None) -> dict:
    """A ``/fabric/view/type_belief`` message (``true_type`` None or < 0: not known, e.g. in the lab)."""
    b = [float(x) for x in belief]
    names = _names(types, len(b), "type")
    best = max(range(len(b)), key=b.__getitem__) if b else None
    known = true_type is not None and 0 <= int(true_type) < len(b)
    return {"t": float(t), "pair": int(pair), "task": task, "step": None, "belief": b, "types": names,
            "most_likely": names[best] if best is not None else None, "most_likely_index": best,
            "true_type": names[int(true_type)] if known else None,
            "true_type_index": int(true_type) if known else None,
            "belief_true": b[int(true_type)] if known else None}


def timeline_message(t: float, action: str, action_index: int, policy: str | None = None,
                     policy_index: int | None = None, pair: int = 0, task=None, step=None) -> dict:
    """A ``/fabric/view/timeline`` message: the robot's action and the policy at a decision."""
    return {"t": float(t), "pair": int(pair), "task": task, "step": step, "action": str(action),
            "action_index": int(action_index), "policy": None if policy is None else str(policy),
            "policy_index": None if policy_index is None else int(policy_index)}


def _pose(x, y, z, q=(1.0, 0.0, 0.0, 0.0)):
    return {"position": {"x": float(x), "y": float(y), "z": float(z)},
            "orientation": {"w": float(q[0]), "x": float(q[1]), "y": float(q[2]), "z": float(q[3])}}


def _rgba(r, g, b, a=1.0):
    return {"r": r, "g": g, "b": b, "a": a}


def _box(pos, size, colour):
    return {"pose": _pose(*pos), "size": dict(zip("xyz", map(float, size))), "color": _rgba(*colour)}


def scene_message(t: float, start_time: float, geometry: Mapping | None = None, poses=None) -> dict:
    """A ``foxglove.SceneUpdate`` of the conveyor scene in the ``world`` frame at ``t``.

    geometry: the scene's numbers (default ``DEFAULT_GEOMETRY``); poses: optional (4, 7) body poses
    (x, y, z, qw, qx, qy, qz) of the cube, hand, head and effector; without them the bodies are drawn
    at their rest positions (the cube at the belt's start)."""
    g = {**DEFAULT_GEOMETRY, **(geometry or {})}
    ns = log_time_ns(start_time, t)
    stamp = {"sec": ns // 10**9, "nsec": ns % 10**9}
    belt_len = g["belt_end"] - g["belt_start"]
    static = [
        _box((0.5 * (g["belt_start"] + g["belt_end"]), 0.0, 0.0005), (belt_len, 2 * g["belt_half_width"], 0.001),
             (0.2, 0.2, 0.2)),
        _box((g["belt_end"] + 0.5 * g["bin_length"], 0.0, 0.0005), (g["bin_length"], 2 * g["belt_half_width"], 0.001),
             (0.6, 0.2, 0.2)),
        _box((g["stop_x"], 0.0, 0.0015), (2 * g["pick_half_length"], 2 * g["belt_half_width"], 0.001),
             (0.0, 1.0, 0.0, 0.3)),
        *[_box((x, g["tray_y"], 0.001), (2 * g["tray_half"], 2 * g["tray_half"], 0.002), (0.3, 0.3, 0.8))
          for x in g["tray_x"]],
    ]
    h = g["cube_half"]
    rest = {"cube": (g["belt_start"] + h, 0.0, h), "hand": g["hand_rest"], "head": g["head_pos"],
            "effector": g["ee_home"]}
    pose = {b: (tuple(map(float, poses[i][:3])), tuple(map(float, poses[i][3:7])))
            for i, b in enumerate(BODIES)} if poses is not None else {b: (rest[b], (1, 0, 0, 0)) for b in BODIES}
    cube = [_box(pose["cube"][0], (2 * h, 2 * h, 2 * h), (0.9, 0.1, 0.1))]
    cube[0]["pose"] = _pose(*pose["cube"][0], q=pose["cube"][1])
    spheres = [{"pose": _pose(*pose[b][0]), "size": {"x": d, "y": d, "z": d}, "color": _rgba(*c)}
               for b, d, c in (("hand", 0.08, (0.9, 0.7, 0.5)), ("head", 0.2, (0.9, 0.7, 0.5)),
                               ("effector", 0.05, (0.5, 0.5, 0.5)))]
    labels = [{"pose": _pose(g["belt_start"], -0.15, 0.05), "billboard": True, "font_size": 14.0,
               "scale_invariant": True, "color": _rgba(0, 0, 0), "text": "conveyor belt"},
              {"pose": _pose(g["tray_x"][0], g["tray_y"] + 0.12, 0.05), "billboard": True, "font_size": 14.0,
               "scale_invariant": True, "color": _rgba(0, 0, 0), "text": "trays"}]
    zero = {"sec": 0, "nsec": 0}
    return {"deletions": [], "entities": [
        {"timestamp": stamp, "frame_id": "world", "id": "conveyor", "lifetime": zero, "frame_locked": False,
         "cubes": static, "spheres": [], "texts": labels},
        {"timestamp": stamp, "frame_id": "world", "id": "bodies", "lifetime": zero, "frame_locked": False,
         "cubes": cube, "spheres": spheres, "texts": []}]}


def layout() -> dict:
    """The Foxglove layout (the JSON Foxglove's "Import layout" reads) of the shared view topics."""
    T = VIEW_TOPICS
    cfg = {
        "3D!scene": {"followTf": "world", "scene": {}, "cameraState": {"distance": 2.5, "phi": 50, "thetaOffset": 30,
                                                                      "targetOffset": [0, 0, 0]},
                     "topics": {T["scene"]: {"visible": True}}},
        "Plot!statebelief": {"title": "state belief (one bar per state, names in the table)", "xAxisVal": "index",
                             "paths": [{"value": f"{T['state_belief']}.belief[:]", "enabled": True,
                                        "timestampMethod": "receiveTime", "label": "P(state)"}],
                             "showLegend": True, "minYValue": 0, "maxYValue": 1},
        "Table!statenames": {"topicPath": f"{T['state_belief']}.named"},
        "Plot!typebelief": {"title": "type belief vs the true type over tasks", "xAxisVal": "timestamp",
                            "paths": [{"value": f"{T['type_belief']}.belief_true", "enabled": True,
                                       "timestampMethod": "receiveTime", "label": "belief on the true type"},
                                      {"value": f"{T['type_belief']}.most_likely_index", "enabled": True,
                                       "timestampMethod": "receiveTime", "label": "most likely type (index)"},
                                      {"value": f"{T['type_belief']}.true_type_index", "enabled": True,
                                       "timestampMethod": "receiveTime", "label": "true type (index)"}],
                            "showLegend": True},
        "StateTransitions!timeline": {"paths": [{"value": f"{T['timeline']}.action", "timestampMethod": "receiveTime",
                                                 "label": "robot action"},
                                                {"value": f"{T['timeline']}.policy", "timestampMethod": "receiveTime",
                                                 "label": "library policy"},
                                                {"value": f"{T['state_belief']}.most_likely",
                                                 "timestampMethod": "receiveTime", "label": "most likely state"}]},
        "RawMessages!types": {"topicPath": T["type_belief"], "expansion": "all"},
    }
    tree = {"direction": "column", "splitPercentage": 62,
            "first": {"direction": "row", "splitPercentage": 45, "first": "3D!scene",
                      "second": {"direction": "column", "splitPercentage": 55, "first": "Plot!statebelief",
                                 "second": {"direction": "row", "first": "Table!statenames",
                                            "second": "RawMessages!types"}}},
            "second": {"direction": "row", "splitPercentage": 50, "first": "StateTransitions!timeline",
                       "second": "Plot!typebelief"}}
    return {"configById": cfg, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
            "layout": tree}


def layout_path(recording) -> Path:
    """Where the layout of a recording goes: ``<recording>.layout.json`` beside it."""
    p = Path(recording)
    return p.with_name(p.name + ".layout.json")


def write_layout(recording) -> Path:
    """Write ``layout()`` beside the recording ``recording``; returns the layout's path."""
    out = layout_path(recording)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(layout(), indent=2), encoding="utf-8")
    return out
