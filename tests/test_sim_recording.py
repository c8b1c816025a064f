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
