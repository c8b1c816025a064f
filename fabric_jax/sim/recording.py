"""MCAP recordings of selected rollout pairs (Foxglove-readable), and reading them back as a step table.

``record_rollout(path, steps, pairs=..., ids=...)`` writes, for every selected pair ``p`` and
every valid decision step, JSON messages (``message_encoding="json"``, JSON-schema described)
on the channels

- ``/sim/pair{p}/observables``: the 9 sensed observables (``obs``, names in the schema) and
  their codes (``code9``, ``code6``);
- ``/sim/pair{p}/recognised``: the recognised gesture (from the observables), the A-POMDP
  observation class, and the human's true action and state;
- ``/sim/pair{p}/belief``: the robot's belief and the ground-truth A-POMDP state;
- ``/sim/pair{p}/action``: the robot's action and the step's duration;
- ``/sim/pair{p}/reward``: the step's team reward and the discounted utility so far;
- ``/sim/pair{p}/tf`` (when the log has body poses, mjx backend): a ``foxglove.FrameTransforms``
  message per step placing the cube, hand, head and effector frames (child of ``world``), which
  Foxglove's 3D panel shows.

Every message carries ``pair``, ``task``, ``subtask``, ``step`` and ``t`` (s: the pair's own time
line, summed step durations over its tasks; also the message log time). Per-pair id columns
(``ids``, e.g. policy_id / type_id) go to the MCAP metadata record ``fabric_sim``.

``read_recording(path)`` joins the channels back into the step table of
``fabric_jax.abps.tables.step_table`` (same columns and dtypes, rows of the recorded pairs).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["record_rollout", "read_recording", "CHANNELS", "RecordingError"]

CHANNELS = ("observables", "recognised", "belief", "action", "reward", "tf")
_OBS_NAMES = ("human_detected", "looking_around", "grasp_attempt", "warning", "idle", "task_success",
              "task_fail", "subtask_success", "subtask_fail")
_GESTURES = ("none", "lookAround", "graspAttempt", "warning", "idle")
_BODIES = ("cube", "hand", "head", "effector")
_KEYS = {"t": {"type": "number"}, "pair": {"type": "integer"}, "task": {"type": "integer"},
         "subtask": {"type": "integer"}, "step": {"type": "integer"}}
_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}


class RecordingError(ValueError):
    """A recording cannot be written or read; the message names the file and field."""


def _schema(title, props, description=""):
    return {"title": title, "type": "object", "description": description,
            "properties": {**_KEYS, **props}, "required": list(_KEYS) + list(props)}


_VEC3 = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_QUAT = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}}
_TIME = {"type": "object", "properties": {"sec": _INT, "nsec": _INT}}
SCHEMAS = {
    "observables": _schema("fabric.sim.Observables", {
        "obs": {"type": "array", "items": {"type": "boolean"}, "description": " ".join(_OBS_NAMES)},
        "code9": _INT, "code6": _INT}, "sensed observables after gesture recognition"),
    "recognised": _schema("fabric.sim.Recognised", {
        "gesture": _STR, "obs_class": _INT, "human_action": _INT, "human_action_name": _STR,
        "human_state": _INT, "human_state_name": _STR}),
    "belief": _schema("fabric.sim.Belief", {
        "belief": {"type": "array", "items": _NUM}, "true_state": _INT, "true_state_name": _STR}),
    "action": _schema("fabric.sim.Action", {"robot_action": _INT, "robot_action_name": _STR, "duration": _NUM}),
    "reward": _schema("fabric.sim.Reward", {"reward": _NUM, "utility": _NUM}),
    # the published Foxglove schema (subset used here), so the 3D panel recognises the channel
    "tf": {"title": "foxglove.FrameTransforms", "type": "object", "properties": {"transforms": {
        "type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "parent_frame_id": _STR, "child_frame_id": _STR,
            "translation": _VEC3, "rotation": _QUAT}}}}},
}
_SCHEMA_NAME = {k: ("foxglove.FrameTransforms" if k == "tf" else v["title"]) for k, v in SCHEMAS.items()}


def _names():
    from fabric_jax.humans import spec

    return spec.HUMAN_ACTIONS, spec.HUMAN_STATES, spec.ROBOT_ACTIONS, spec.APOMDP_STATES


def _gesture(obs):
    if not obs[0]:
        return "none"
    for i, g in ((3, "warning"), (2, "graspAttempt"), (1, "lookAround"), (4, "idle")):
        if obs[i]:
            return g
    return "none"


def record_rollout(path, steps, pairs=None, ids=None, gamma: float = 0.98, state_names=None,
                   metadata: dict | None = None, start_time: float | None = None, type_belief=None,
                   type_names=None, policy_names=None, geometry=None) -> Path:
    """Write the valid steps of the selected ``pairs`` of a full ``StepLog`` to an MCAP file.

    steps: ``StepLog`` with axes (n_pairs, n_tasks, max_steps, ...) (``log_steps=True``);
    pairs: indices to record (default all); ids: dict of per-pair arrays (length n_pairs);
    gamma: the scenario's discount (for the running utility); state_names: the A-POMDP's state
    names (default the user-study model's). start_time: the recording's start (s since the epoch,
    default now): log times are start_time + t. The first recorded pair is also written on the
    shared view topics of ``fabric_jax.foxglove`` (the runtime's ``--record`` writes the same), with
    the layout beside the file (``<path>.layout.json``): type_belief (n_pairs, n_tasks, n_types),
    optional, the type belief after each task; type_names / policy_names: names for ids' type_id /
    policy_id; geometry: the scene's numbers (``fabric_jax.foxglove.DEFAULT_GEOMETRY`` keys).
    Returns the path.
    """
    from mcap.writer import Writer

    from fabric_jax import foxglove as fx

    if steps.robot_action is None:
        raise RecordingError("record_rollout: the step log was recorded with log_steps=False")
    valid = np.asarray(steps.valid)
    if valid.ndim != 3:
        raise RecordingError(f"record_rollout: StepLog.valid has shape {valid.shape}, expected (pairs, tasks, steps)")
    n_p = valid.shape[0]
    pairs = np.arange(n_p) if pairs is None else np.asarray(pairs, np.int64).ravel()
    if pairs.size and (pairs.min() < 0 or pairs.max() >= n_p):
        raise RecordingError(f"record_rollout: field 'pairs': indices outside 0..{n_p - 1}: {pairs.tolist()}")
    ids = {k: np.asarray(v) for k, v in (ids or {}).items()}
    for k, v in ids.items():
        if v.shape != (n_p,):
            raise RecordingError(f"record_rollout: field 'ids[{k}]': shape {v.shape}, expected ({n_p},)")
    h_names, hs_names, r_names, ap_names = _names()
    ap_names = tuple(state_names) if state_names else ap_names
    a = {k: (None if v is None else np.asarray(v)) for k, v in steps._asdict().items()}
    has_poses = a.get("poses") is not None
    start = fx.now() if start_time is None else float(start_time)
    if type_belief is not None:
        type_belief = np.asarray(type_belief, np.float64)
        if type_belief.ndim != 3 or type_belief.shape[:2] != valid.shape[:2]:
            raise RecordingError(f"record_rollout: field 'type_belief': shape {type_belief.shape}, expected "
                                 f"({valid.shape[0]}, {valid.shape[1]}, n_types)")

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    seq = 0
    with open(tmp, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="fabric_jax.sim.recording")
        meta = {"pairs": json.dumps([int(p) for p in pairs]), "ids": json.dumps(
            {k: {str(int(p)): v[p].item() for p in pairs} for k, v in ids.items()}), "id_dtypes": json.dumps({k: v.dtype.str for k, v in ids.items()}), "gamma": repr(float(gamma)),
                "belief_size": str(a["belief"].shape[-1]), "start_time": repr(start)}
        meta.update({str(k): str(v) for k, v in (metadata or {}).items()})
        w.add_metadata("fabric_sim", meta)
        sids = {k: w.register_schema(name=_SCHEMA_NAME[k], encoding="jsonschema", data=json.dumps(s).encode())
                for k, s in SCHEMAS.items()}
        vsid = {k: w.register_schema(name=fx.SCHEMA_NAMES[k], encoding="jsonschema", data=json.dumps(s).encode())
                for k, s in fx.VIEW_SCHEMAS.items()}
        vch = {k: w.register_channel(topic=fx.VIEW_TOPICS[k], message_encoding="json", schema_id=vsid[k])
               for k in fx.VIEW_TOPICS if k != "type_belief" or type_belief is not None}

        def view(kind, msg, t_s):
            nonlocal seq
            seq += 1
            vns = fx.log_time_ns(start, t_s)
            w.add_message(vch[kind], log_time=vns, publish_time=vns, sequence=seq,
                          data=json.dumps(msg, allow_nan=False).encode())

        def id_of(name, p):
            return int(ids[name][p]) if name in ids else None

        for p in pairs:
            ch = {k: w.register_channel(topic=f"/sim/pair{int(p)}/{k}", message_encoding="json", schema_id=sids[k])
                  for k in CHANNELS if k != "tf" or has_poses}
            twin = p == pairs[0]  # the pair shown on the shared view topics
            if twin:
                view("scene", fx.scene_message(0.0, start, geometry), 0.0)
            t = 0.0
            for task in range(valid.shape[1]):
                util, disc = 0.0, 1.0
                for k in np.flatnonzero(valid[p, task]):
                    i = (p, task, k)
                    key = {"t": t, "pair": int(p), "task": int(task), "subtask": int(a["subtask"][i]), "step": int(k)}
                    obs = [bool(x) for x in a["obs"][i]]
                    rew = float(a["reward"][i])
                    util += disc * rew
                    disc *= gamma
                    ha, hs, ts, ra = (int(a[n][i]) for n in ("human_action", "human_state", "true_state",
                                                               "robot_action"))
                    msgs = {
                        "observables": {**key, "obs": obs, "code9": int(a["code9"][i]), "code6": int(a["code6"][i])},
                        "recognised": {**key, "gesture": _gesture(obs), "obs_class": int(a["obs_class"][i]),
                                       "human_action": ha, "human_action_name": h_names[ha], "human_state": hs,
                                       "human_state_name": hs_names[hs]},
                        "belief": {**key, "belief": [float(x) for x in a["belief"][i]], "true_state": ts,
                                   "true_state_name": ap_names[ts] if ts < len(ap_names) else str(ts)},
                        "action": {**key, "robot_action": ra, "robot_action_name": r_names[ra],
                                   "duration": float(a["duration"][i])},
                        "reward": {**key, "reward": rew, "utility": util},
                    }
                    ns = fx.log_time_ns(start, t)
                    if has_poses:
                        stamp = {"sec": ns // 10**9, "nsec": ns % 10**9}
                        msgs["tf"] = {"transforms": [
                            {"timestamp": stamp, "parent_frame_id": "world", "child_frame_id": f"pair{int(p)}/{b}",
                             "translation": dict(zip("xyz", map(float, pose[:3]))),
                             "rotation": {"w": float(pose[3]), "x": float(pose[4]), "y": float(pose[5]),
                                          "z": float(pose[6])}}
                            for b, pose in zip(_BODIES, a["poses"][i])]}
                    for kind, msg in msgs.items():
                        seq += 1
                        w.add_message(ch[kind], log_time=ns, publish_time=ns, sequence=seq,
                                      data=json.dumps(msg, allow_nan=False).encode())
                    if twin:
                        view("state_belief", fx.state_belief_message(t, a["belief"][i], ap_names, ts, int(p), int(task),
                                                                     int(k)), t)
                        pid = id_of("policy_id", p)
                        pname = (policy_names[pid] if policy_names is not None and pid is not None
                                 and 0 <= pid < len(policy_names) else (None if pid is None else f"policy {pid}"))
                        view("timeline", fx.timeline_message(t, r_names[ra], ra, pname, pid, int(p), int(task),
                                                             int(k)), t)
                        if has_poses:
                            view("scene", fx.scene_message(t, start, geometry, a["poses"][i]), t)
                    t += float(a["duration"][i])
                if twin and type_belief is not None:
                    view("type_belief", fx.type_belief_message(t, type_belief[p, task], type_names,
                                                               id_of("type_id", p), int(p), int(task)), t)
        w.finish()
    tmp.replace(path)
    fx.write_layout(path)
    return path


def read_recording(path, poses: bool = False):
    """The step table (``abps.tables.step_table`` columns and dtypes) of a ``record_rollout`` file.

    poses=True adds ``pose_<body>_<x|y|z|qw|qx|qy|qz>`` columns from the ``tf`` channels.
    """
    import pandas as pd
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    rows: dict[tuple, dict] = {}
    by_time: dict[tuple, dict] = {}
    tfs = []
    meta = None
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for m in reader.iter_metadata():
                if m.name == "fabric_sim":
                    meta = dict(m.metadata)
            f.seek(0)
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(log_time_order=True):
                parts = channel.topic.strip("/").split("/")
                if len(parts) != 3 or parts[0] != "sim" or parts[2] not in CHANNELS:
                    continue
                d = json.loads(message.data)
                if parts[2] == "tf":
                    if poses:
                        tfs.append((int(parts[1][4:]), message.log_time, d))
                    continue
                rec = rows.setdefault((d["pair"], d["task"], d["step"]), {})
                rec.update(d)
                by_time[(d["pair"], message.log_time)] = rec
    except (OSError, ValueError, KeyError, McapError) as e:
        raise RecordingError(f"{path}: cannot read the recording: {e}") from e
    for p, ns, d in tfs:
        rec = by_time.get((p, ns))
        if rec is None:
            raise RecordingError(f"{path}: /sim/pair{p}/tf at {ns} ns matches no step")
        for tr in d["transforms"]:
            b = tr["child_frame_id"].split("/")[-1]
            rec.update({f"pose_{b}_{c}": tr["translation"][c] for c in "xyz"})
            rec.update({f"pose_{b}_q{c}": tr["rotation"][c] for c in "wxyz"})
    if meta is None:
        raise RecordingError(f"{path}: field 'metadata.fabric_sim' missing (not a fabric_jax.sim recording)")
    n_bel = int(meta["belief_size"])
    ids = json.loads(meta["ids"])
    cols = ["pair", "task", "subtask", "step", *ids, "robot_action", "obs_class", "true_state", "code9", "code6",
            "human_action", "human_state", "reward", "duration", *(f"obs_{i}" for i in range(9)),
            *(f"belief_{i}" for i in range(n_bel))]
    out = []
    for key in sorted(rows):
        r = rows[key]
        missing = [c for c in ("obs", "belief", "robot_action", "reward", "obs_class") if c not in r]
        if missing:
            raise RecordingError(f"{path}: pair {key[0]} task {key[1]} step {key[2]}: channel field(s) {missing} missing")
        row = {c: r[c] for c in ("pair", "task", "subtask", "step", "robot_action", "obs_class", "true_state",
                                 "code9", "code6", "human_action", "human_state", "reward", "duration")}
        for k, v in ids.items():
            row[k] = v[str(r["pair"])]
        row.update({f"obs_{i}": b for i, b in enumerate(r["obs"])})
        row.update({f"belief_{i}": b for i, b in enumerate(r["belief"])})
        if poses:
            row.update({k: v for k, v in r.items() if k.startswith("pose_")})
        out.append(row)
    df = pd.DataFrame(out, columns=cols + (sorted({k for r in out for k in r if k.startswith("pose_")}) if poses else []))
    for c in ("pair", "task", "step"):
        df[c] = df[c].astype(np.int64)
    for c in ("subtask", "robot_action", "obs_class", "true_state", "code9", "code6", "human_action", "human_state"):
        df[c] = df[c].astype(np.int32)
    for c in ("reward", "duration", *(f"belief_{i}" for i in range(n_bel))):
        df[c] = df[c].astype(np.float32)
    for i in range(9):
        df[f"obs_{i}"] = df[f"obs_{i}"].astype(bool)
    for k, dt in json.loads(meta.get("id_dtypes", "{}")).items():
        df[k] = df[k].astype(np.dtype(dt))
    return df
