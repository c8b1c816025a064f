"""MCAP recordings of rollout pairs: Foxglove-style JSON-schema channels, and a round trip back to the step table."""

import json

import jax
import numpy as np
import pandas as pd
import pytest

from fabric_jax.abps.tables import step_table
from fabric_jax.humans.model import known_types
from fabric_jax.sim import controllers as ctl
from fabric_jax.foxglove import VIEW_TOPICS
from fabric_jax.sim.recording import CHANNELS, RecordingError, read_recording, record_rollout
from fabric_jax.sim.rollout import Scenario, rollout
from tests.cheap_policy import controller_library

SC = Scenario(n_tasks=2, max_steps=24)


@pytest.fixture(scope="module")
def run():
    lib = controller_library((ctl.APOMDP, ctl.REACTIVE))
    steps, tasks, (pid, tid, seed) = rollout(jax.random.key(2), lib, known_types().traits[:3], SC)
    return steps, tasks, dict(policy_id=pid, type_id=tid)


def test_round_trip_to_the_step_table(run, tmp_path):
    steps, _, ids = run
    pairs = [1, 4]
    path = record_rollout(tmp_path / "r.mcap", steps, pairs=pairs, ids=ids, gamma=SC.gamma)
    got = read_recording(path)
    want = step_table(steps, ids)
    want = want[want.pair.isin(pairs)].reset_index(drop=True)
    assert len(got) == len(want) > 0
    pd.testing.assert_frame_equal(got[want.columns.tolist()], want, check_dtype=True)


def test_channels_are_json_schema_and_utility_matches(run, tmp_path):
    from mcap.reader import make_reader

    steps, tasks, ids = run
    path = record_rollout(tmp_path / "r.mcap", steps, pairs=[0], ids=ids, gamma=SC.gamma)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic: c for c in summary.channels.values()}
    # no poses in an event-backend log: no tf channel
    assert {t for t in topics if t.startswith("/sim/")} == {f"/sim/pair0/{k}" for k in CHANNELS if k != "tf"}
    # the shared view topics (the runtime writes the same); no type belief given, no type-belief channel
    assert {t for t in topics if not t.startswith("/sim/")} == {v for k, v in VIEW_TOPICS.items() if k != "type_belief"}
    for c in topics.values():
        assert c.message_encoding == "json"
        sch = summary.schemas[c.schema_id]
        assert sch.encoding == "jsonschema" and json.loads(sch.data)["type"] == "object"
    last = {}
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=["/sim/pair0/reward"]):
            d = json.loads(m.data)
            last[d["task"]] = d["utility"]
    np.testing.assert_allclose([last[t] for t in sorted(last)], np.asarray(tasks.utility)[0], rtol=1e-5, atol=1e-5)


def test_bad_input_names_the_field(run, tmp_path):
    steps, _, _ = run
    with pytest.raises(RecordingError, match="field 'pairs'"):
        record_rollout(tmp_path / "x.mcap", steps, pairs=[99])
    with pytest.raises(RecordingError, match=r"field 'ids\[policy_id\]'"):
        record_rollout(tmp_path / "x.mcap", steps, ids={"policy_id": np.zeros(2)})
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap")
    with pytest.raises(RecordingError, match="junk.mcap"):
        read_recording(tmp_path / "junk.mcap")


def _topics_and_times(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        schemas = {c.topic: (summary.schemas[c.schema_id].name, json.loads(summary.schemas[c.schema_id].data))
                   for c in summary.channels.values()}
    msgs = {}
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=True):
            msgs.setdefault(ch.topic, []).append((m.log_time, json.loads(m.data)))
    return schemas, msgs


def test_sim_and_runtime_recordings_share_the_view_topics_schemas_and_layout(run, tmp_path):
    import time

    from fabric_jax import foxglove as fx
    from fabric_jax import vocab
    from fabric_jax.runtime.recorder import McapRecorder

    steps, tasks, ids = run
    n_types = 3
    tb = np.full(np.asarray(steps.valid).shape[:2] + (n_types,), 1.0 / n_types)
    t0 = 1_765_000_000.0  # a real start time (December 2025)
    sim = record_rollout(tmp_path / "sim.mcap", steps, pairs=[1, 4], ids=ids, gamma=SC.gamma, start_time=t0,
                         type_belief=tb, type_names=["a", "b", "c"])
    lab = tmp_path / "lab.mcap"
    with McapRecorder(lab) as r:
        r.write("decisions", {"t": 0.5, "reason": "obs", "belief": [1 / 12] * 12, "action": "grasp",
                              "action_index": 1, "policy": "base", "policy_index": 0, "task": 0, "step": 0,
                              "latency_ms": 1.0}, 0.5)
        r.write("events", {"event": "task_end", "task": 0, "type_belief": [0.25, 0.75]}, 2.0)
    s_sch, s_msg = _topics_and_times(sim)
    l_sch, l_msg = _topics_and_times(lab)
    for topic in fx.VIEW_TOPICS.values():
        assert topic in s_sch and topic in l_sch, topic
        assert s_sch[topic] == l_sch[topic], f"{topic}: the simulator's and the runtime's schemas differ"
        assert s_msg.get(topic) and l_msg.get(topic), f"{topic}: no messages"
    # log times are wall-clock: the given start (sim) or now (runtime), never 1970
    s_first = min(ts for v in s_msg.values() for ts, _ in v)
    assert s_first == int(t0 * 1e9)
    l_first = min(ts for v in l_msg.values() for ts, _ in v)
    assert abs(l_first / 1e9 - time.time()) < 600
    # the twin shown on the view topics is the first recorded pair, its states named
    sb = [d for _, d in s_msg[fx.VIEW_TOPICS["state_belief"]]]
    assert {d["pair"] for d in sb} == {1} and len(sb) == int(np.asarray(steps.valid)[1].sum())
    assert len(sb[0]["states"]) == len(sb[0]["belief"]) and sb[0]["states"] == list(vocab.APOMDP_STATES)
    assert [r["state"] for r in sb[0]["named"]] == sb[0]["states"]
    tl = [d for _, d in s_msg[fx.VIEW_TOPICS["timeline"]]]
    assert [d["action"] for d in tl] == [vocab.ROBOT_ACTIONS[a] for a in np.asarray(steps.robot_action)[1][
        np.asarray(steps.valid)[1]]]
    tbm = [d for _, d in s_msg[fx.VIEW_TOPICS["type_belief"]]]
    assert len(tbm) == np.asarray(steps.valid).shape[1] and tbm[0]["true_type"] == ["a", "b", "c"][int(ids["type_id"][1])]
    lab_sb = l_msg[fx.VIEW_TOPICS["state_belief"]][0][1]
    assert lab_sb["states"] == list(vocab.APOMDP_STATES)
    assert l_msg[fx.VIEW_TOPICS["type_belief"]][0][1]["most_likely_index"] == 1
    # the conveyor scene: belt, bin, pick zone and every tray as cubes, on a channel with messages
    scene = s_msg[fx.VIEW_TOPICS["scene"]][0][1]
    conveyor = next(e for e in scene["entities"] if e["id"] == "conveyor")
    assert len(conveyor["cubes"]) == 3 + len(fx.DEFAULT_GEOMETRY["tray_x"]) and conveyor["frame_id"] == "world"
    # one layout beside both, naming only topics both recordings have
    for rec in (sim, lab):
        lay = json.loads(fx.layout_path(rec).read_text())
        assert lay == fx.layout()
    used = set()
    for panel in fx.layout()["configById"].values():
        for p in [panel.get("topicPath")] + [q["value"] for q in panel.get("paths", [])] + list(panel.get("topics", {})):
            if p:
                used.add("/" + p.strip("/").split(".")[0])
    assert used == set(fx.VIEW_TOPICS.values())


def test_view_geometry_is_the_scene_configs():
    from fabric_jax import foxglove as fx
    from fabric_jax.sim.scene import SceneConfig

    cfg = SceneConfig()
    for k, v in fx.DEFAULT_GEOMETRY.items():
        np.testing.assert_allclose(np.asarray(getattr(cfg, k), float), np.asarray(v, float), err_msg=k)
