"""Scale-out: sharded solve / rollout / ABPS training on 4 forced host devices equal one device;
two jax.distributed processes (2 devices each) assemble the same ABPS models; shard files."""

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fabric_jax.scale import distributed as dist
from fabric_jax.scale import sharding as shd

REPO = Path(__file__).resolve().parents[1]

# Shared by every subprocess: a tiny library (cheap alpha vectors, no solve), 3 types, 9 pairs.
_SETUP = textwrap.dedent("""
    import sys, json
    import jax, jax.numpy as jnp, numpy as np, pandas as pd
    from fabric_jax.abps.library import Library
    from fabric_jax.humans.model import known_types
    from fabric_jax.models.library import user_study_apomdp
    from fabric_jax.models.pomdp import stack
    from fabric_jax.sim import controllers as ctl
    from fabric_jax.sim.rollout import Scenario
    from fabric_jax.solvers.policy import Policy

    def tiny_library():
        m = user_study_apomdp().as_jax()
        r = jnp.sum(m.T * m.R, -1)
        pol = Policy(alphas=r, actions=jnp.arange(r.shape[0], dtype=jnp.int32), valid=jnp.ones(r.shape[0], bool),
                     lower=jnp.float32(0), upper=jnp.float32(0), iterations=jnp.int32(0),
                     converged=jnp.bool_(False))
        kinds = (ctl.APOMDP, ctl.REACTIVE, ctl.NONE)
        rps = stack([ctl.make_robot_policy(k, m, pol) for k in kinds])
        return Library(names=("apomdp", "reactive", "none"), robot_policies=rps, models=stack([m] * 3),
                       policies=stack([pol] * 3), kinds=np.asarray(kinds), obs_model="user_study",
                       report=pd.DataFrame())

    LIB = tiny_library()
    TYPES = np.asarray(known_types().traits)[[0, 5, 15]]
    NAMES = ("t0", "t5", "t15")
    SC = Scenario(max_steps=16)
    N_TASKS = 2
    KEY = jax.random.key(7)
""")

_DEVICES = _SETUP + textwrap.dedent("""
    import dataclasses
    from fabric_jax.abps.training import train_abps
    from fabric_jax.models.perturb import perturb_batch
    from fabric_jax.sim.rollout import rollout_pairs
    from fabric_jax.solvers.pbvi import PBVIConfig
    from fabric_jax.scale import sharding as shd

    import time
    T0 = time.time()
    def tick(what):
        print(f"{what}: {time.time() - T0:.1f} s", flush=True)

    out = sys.argv[1]
    assert len(jax.devices()) == 4, jax.devices()
    res = {}
    # solve: 5 models (padded to 8 on 4 devices, to 6 on 1), 2 per lax.map step
    models = perturb_batch(jax.random.PRNGKey(1), user_study_apomdp().as_jax(), 5)
    cfg = PBVIConfig(n_beliefs=8, max_iter=4, n_walkers=2, upper="fib")
    for nd in (4, 1):
        pol = shd.sharded_solve(models, cfg, jax.random.PRNGKey(2), mesh=nd, chunk=2)
        for f in ("alphas", "actions", "valid", "lower", "upper", "iterations", "converged"):
            res[f"solve{nd}.{f}"] = np.asarray(getattr(pol, f))
    tick("solve")
    # rollout: 9 pairs, not a grid, with the training scenario (shares its compile)
    sc = dataclasses.replace(SC, n_tasks=N_TASKS, obs_model="user_study", log_steps=True)
    pid = np.array([2, 0, 1, 1, 0, 2, 0, 0, 1], np.int32)
    tid = np.array([0, 2, 1, 0, 0, 1, 2, 1, 2], np.int32)
    one = rollout_pairs(jax.random.key(5), LIB.robot_policies, TYPES, pid, tid, sc)
    four = shd.sharded_rollout_pairs(jax.random.key(5), LIB.robot_policies, TYPES, pid, tid, sc, mesh=4)
    for tag, (steps, tasks) in (("one", one), ("four", four)):
        for f, v in list(steps._asdict().items()) + list(tasks._asdict().items()):
            if v is not None:
                res[f"roll_{tag}.{f}"] = np.asarray(v)
    tick("rollout")
    # ABPS training on the 3 x 3 grid
    ref = train_abps(KEY, LIB, TYPES, SC, n_tasks=N_TASKS, return_logs=True, type_names=NAMES)
    got = shd.sharded_train_abps(KEY, LIB, TYPES, SC, n_tasks=N_TASKS, return_logs=True, type_names=NAMES, mesh=4)
    for tag, r in (("ref", ref), ("four", got)):
        res[f"{tag}.mu"], res[f"{tag}.sigma"] = np.asarray(r[0].mu), np.asarray(r[0].sigma)
        res[f"{tag}.log_probs"] = np.asarray(r[1].log_probs)
        r[2].to_parquet(f"{out}.{tag}.parquet")
    tick("train")
    np.savez(out, **res)
""")

_PROCESS = textwrap.dedent("""
    import sys
    from fabric_jax.scale import distributed as dist

    port, pid, outdir = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    # before any JAX computation (the setup below builds the library)
    info = dist.init_distributed(dict(coordinator=f"localhost:{port}", num_processes=2, process_id=pid))
""") + _SETUP + textwrap.dedent("""
    assert (info.process_id, info.num_processes, info.n_local_devices) == (pid, 2, 2), info
    r = dist.distributed_train_abps(KEY, LIB, TYPES, outdir, SC, n_tasks=N_TASKS, type_names=NAMES)
    if info.is_main:
        np.savez(outdir + "/models.npz", mu=np.asarray(r[0].mu), sigma=np.asarray(r[0].sigma),
                 log_probs=np.asarray(r[1].log_probs))
    else:
        assert r is None
    print("done", pid, flush=True)
""")


def _env(n_devices):
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=f"--xla_force_host_platform_device_count={n_devices}",
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return env


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Start the 4-device run and the two distributed processes together; wait for all three."""
    tmp = tmp_path_factory.mktemp("scale")
    dev_out = str(tmp / "devices.npz")
    procdir = tmp / "procs"
    procdir.mkdir()
    port = str(_free_port())
    jobs = [subprocess.Popen([sys.executable, "-c", _DEVICES, dev_out], env=_env(4), stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, cwd=REPO)]
    for pid in (0, 1):
        jobs.append(subprocess.Popen([sys.executable, "-c", _PROCESS, port, str(pid), str(procdir)], env=_env(2),
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO))
    outs = []
    for j in jobs:
        try:
            o, _ = j.communicate(timeout=600)
        except subprocess.TimeoutExpired:
            for k in jobs:
                k.kill()
            pytest.fail("scale subprocess timed out")
        outs.append((j.returncode, o))
    return dict(dev_out=dev_out, procdir=procdir, outs=outs)


@pytest.fixture(scope="module")
def dev(runs):
    rc, out = runs["outs"][0]
    assert rc == 0, out[-4000:]
    with np.load(runs["dev_out"]) as z:
        return {k: z[k] for k in z.files}


def test_sharded_solve_is_bit_identical_on_4_and_1_devices_with_padding(dev):
    for f in ("alphas", "actions", "valid", "lower", "upper", "iterations", "converged"):
        a, b = dev[f"solve4.{f}"], dev[f"solve1.{f}"]
        assert a.shape[0] == 5, (f, a.shape)  # padding stripped
        np.testing.assert_array_equal(a, b, err_msg=f)
    assert np.all(np.isfinite(dev["solve4.lower"])) and np.all(dev["solve4.lower"] <= dev["solve4.upper"] + 1e-4)
    assert len(np.unique(dev["solve4.lower"])) > 1  # five distinct models, not five copies of one


def test_sharded_rollout_pairs_equals_rollout_pairs_on_one_device(dev):
    names = sorted(k.split(".", 1)[1] for k in dev if k.startswith("roll_one."))
    assert "utility" in names and "code9" in names
    for f in names:
        a, b = dev[f"roll_one.{f}"], dev[f"roll_four.{f}"]
        assert a.shape == b.shape and a.shape[0] == 9, (f, a.shape, b.shape)
        np.testing.assert_array_equal(a, b, err_msg=f)
    np.testing.assert_array_equal(dev["roll_four.policy_id"][:, 0], [2, 0, 1, 1, 0, 2, 0, 0, 1])


def test_sharded_train_abps_equals_train_abps(dev, runs):
    for f in ("mu", "sigma", "log_probs"):
        np.testing.assert_array_equal(dev[f"ref.{f}"], dev[f"four.{f}"], err_msg=f)
    assert dev["four.mu"].shape == (3, 3) and dev["four.log_probs"].shape == (3, 3, 64)
    ref = pd.read_parquet(runs["dev_out"] + ".ref.parquet")
    got = pd.read_parquet(runs["dev_out"] + ".four.parquet")
    pd.testing.assert_frame_equal(ref, got)
    assert len(got) == 9 * 2 and set(got.type) == {"t0", "t5", "t15"}


def test_two_processes_assemble_the_one_device_models(dev, runs):
    for rc, out in runs["outs"][1:]:
        assert rc == 0, out[-4000:]
    pd_ = runs["procdir"]
    shards = sorted(p.name for p in pd_.glob("shard-*.npz"))
    assert shards == ["shard-00000-of-00002.npz", "shard-00001-of-00002.npz"]
    with np.load(pd_ / "models.npz") as z:
        for f in ("mu", "sigma", "log_probs"):
            np.testing.assert_array_equal(z[f], dev[f"ref.{f}"], err_msg=f)
    ref = pd.read_parquet(runs["dev_out"] + ".ref.parquet")
    pd.testing.assert_frame_equal(pd.read_parquet(pd_ / "tasks.parquet"), ref)
    # each process wrote its own block's table, with global pair numbers
    parts = [pd.read_parquet(p) for p in sorted(pd_.glob("tasks-shard-*.parquet"))]
    assert [len(p) for p in parts] == [4 * 2, 5 * 2]
    assert parts[1].pair.min() == 4


# --------------------------------------------------------------------------- in-process (no compile)


def test_padding_repeats_the_last_element_and_masks_it():
    assert shd.padded_size(9, 4) == (12, 3)
    assert shd.padded_size(9, 4, chunk=2) == (16, 2)
    assert shd.padded_size(8, 1, chunk=2) == (8, 2)
    tree = {"a": np.arange(5), "b": np.arange(10.0).reshape(5, 2)}
    p, mask = shd.pad_batch(tree, 8)
    np.testing.assert_array_equal(p["a"], [0, 1, 2, 3, 4, 4, 4, 4])
    np.testing.assert_array_equal(p["b"][5:], np.tile([8.0, 9.0], (3, 1)))
    np.testing.assert_array_equal(mask, [True] * 5 + [False] * 3)
    np.testing.assert_array_equal(shd.unpad(p, 5)["a"], np.arange(5))
    with pytest.raises(ValueError, match="disagree"):
        shd.pad_batch({"a": np.arange(5), "b": np.arange(4)}, 8)
    with pytest.raises(ValueError, match="empty batch"):
        shd.padded_size(0, 4)


def test_make_mesh_refuses_more_devices_than_there_are():
    import jax

    with pytest.raises(ValueError, match="devices=99"):
        shd.make_mesh(99)
    assert shd.make_mesh(1).shape["batch"] == 1 and shd.make_mesh().shape["batch"] == len(jax.local_devices())


def test_init_distributed_single_process_is_a_noop_and_bad_settings_are_named():
    info = dist.init_distributed(dict(coordinator=None, num_processes=None, process_id=None, auto=False))
    assert (info.process_id, info.num_processes) == (0, 1) and info.is_main
    assert dist.init_distributed(None).num_processes == 1
    with pytest.raises(dist.DistributedError, match="distributed.coordinator"):
        dist.init_distributed(dict(num_processes=2, process_id=0))
    with pytest.raises(dist.DistributedError, match="distributed.process_id"):
        dist.init_distributed(dict(coordinator="localhost:1", num_processes=2, process_id=2))


def test_process_blocks_cover_the_batch():
    blocks = [dist.process_block(10, dist.ProcessInfo(p, 3, 1)) for p in range(3)]
    assert blocks[0][0] == 0 and blocks[-1][1] == 10
    assert all(b[1] == c[0] for b, c in zip(blocks, blocks[1:]))
    assert max(b - a for a, b in blocks) - min(b - a for a, b in blocks) <= 1


def test_shards_of_a_simulated_3_process_split_assemble_in_global_order(tmp_path):
    n = 10
    x = np.arange(n * 2.0).reshape(n, 2)
    for p in (2, 0, 1):  # written out of order
        info = dist.ProcessInfo(p, 3, 1)
        a, b = dist.process_block(n, info)
        dist.write_shard(tmp_path, np.arange(a, b), cat={"x": x[a:b]}, sums={"c": np.full(3, p + 1.0)},
                         tables={"t": pd.DataFrame({"i": np.arange(a, b)})}, meta={"stage": "test"}, info=info)
    sh = dist.assemble_shards(tmp_path, expect_processes=3)
    assert sh.n == n and sh.meta["stage"] == "test"
    np.testing.assert_array_equal(sh.arrays["x"], x)
    np.testing.assert_array_equal(sh.arrays["c"], [6.0, 6.0, 6.0])
    np.testing.assert_array_equal(sh.tables["t"].i, np.arange(n))
    with pytest.raises(dist.DistributedError, match="expected 4"):
        dist.assemble_shards(tmp_path, expect_processes=4)
    (tmp_path / "shard-00001-of-00003.npz").unlink()
    with pytest.raises(dist.DistributedError, match=r"processes \[1\] missing"):
        dist.assemble_shards(tmp_path)


def test_overlapping_shards_are_refused(tmp_path):
    for p in (0, 1):
        dist.write_shard(tmp_path, np.arange(3), cat={"x": np.zeros(3)}, info=dist.ProcessInfo(p, 2, 1))
    with pytest.raises(dist.DistributedError, match="duplicated"):
        dist.assemble_shards(tmp_path)
    with pytest.raises(dist.DistributedError, match="no shard files"):
        dist.assemble_shards(tmp_path / "nowhere")
