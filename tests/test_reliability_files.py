"""Model files and exports under hostile input (issue 15, items 10-11): declared sizes checked before
allocating, float32-unrepresentable values refused at load, a BOM accepted, zip bombs and manifest
tampering detected."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest

from fabric_jax.artifacts import ArtifactError, load_artifacts
from fabric_jax.models.cassandra import parse_pomdp
from fabric_jax.models.io import MAX_MODEL_BYTES_ENV, ModelFormatError, load_model
from fabric_jax.models.pomdp import ModelError
from fabric_jax.runtime.synthetic import write_random_export
from tests.export_helpers import copy_export, rehash
from tests.memory import traced_peak

SMALL = """discount: 0.95
values: reward
states: 2
actions: 2
observations: 2
T: * uniform
O: * uniform
R: * : * : * : * 1
"""


def _write(tmp_path, text: str | bytes, name="m.pomdp"):
    p = tmp_path / name
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    return p


# --------------------------------------------------------------------------- item 10: declared sizes


@pytest.mark.parametrize("line, needle", [
    ("states: 10000000", "10000000 states"),
    ("observations: 100000000", "100000000 observations"),
])
def test_huge_declared_sizes_are_refused_before_allocating(tmp_path, line, needle):
    key = line.split(":")[0]
    text = SMALL.replace(f"{key}: 2", line)
    p = _write(tmp_path, text)
    assert p.stat().st_size < 200
    with traced_peak() as peak, pytest.raises(ModelFormatError) as e:
        load_model(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: a {p.stat().st_size}-byte file declaring") and needle in msg
    assert "dense tables need about" in msg and "allowed" in msg
    assert peak[0] < 16 << 20, f"{peak[0]} bytes allocated before refusing"


def test_the_size_limit_is_the_configured_one(tmp_path, monkeypatch):
    p = _write(tmp_path, SMALL.replace("states: 2", "states: 40"))
    assert load_model(p).n_states == 40, "a small model loads under the default limit"
    monkeypatch.setenv(MAX_MODEL_BYTES_ENV, "10000")  # 40 states x 2 actions need ~ 56 KB
    with pytest.raises(ModelFormatError, match=f"set by \\${MAX_MODEL_BYTES_ENV}"):
        load_model(p)


# --------------------------------------------------------------------------- item 11: float32, BOM


@pytest.mark.parametrize("edit, field, needle", [
    (("* 1\n", "* 1e308\n"), "R[a=a0, s=s0, s'=s0]", "beyond float32"),
    (("* 1\n", "* -1e39\n"), "R[a=a0, s=s0, s'=s0]", "beyond float32"),
    (("0.95", "0.99999999"), "gamma", "rounds to 1.0 in float32"),
    (("* 1\n", "* 1e37\n"), "R:", "give values up to"),
])
def test_values_beyond_float32_are_refused_at_load_naming_the_field(tmp_path, edit, field, needle):
    p = _write(tmp_path, SMALL.replace(*edit))
    with pytest.raises(ModelError) as e:
        load_model(p)
    msg = str(e.value)
    assert msg.startswith(str(p)) and field in msg and needle in msg


def test_a_discount_of_exactly_one_and_ordinary_values_still_load(tmp_path):
    assert float(load_model(_write(tmp_path, SMALL.replace("0.95", "1"), "g.pomdp")).gamma) == 1.0
    assert float(load_model(_write(tmp_path, SMALL.replace("* 1\n", "* 1e30\n"), "r.pomdp")).R.max()) == 1e30


def test_a_utf8_bom_is_accepted(tmp_path):
    plain = load_model(_write(tmp_path, SMALL, "plain.pomdp"))
    bom = load_model(_write(tmp_path, b"\xef\xbb\xbf" + SMALL.encode(), "bom.pomdp"))
    np.testing.assert_array_equal(bom.T, plain.T)
    assert bom.states == plain.states and float(bom.gamma) == 0.95
    assert parse_pomdp("\ufeff" + SMALL).n_states == 2


# --------------------------------------------------------------------------- item 11: exports


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    return write_random_export(tmp_path_factory.mktemp("exp") / "export", seed=5)


@pytest.fixture()
def copy(export, tmp_path):
    return copy_export(export, tmp_path)


def test_a_byte_flip_in_the_manifest_config_is_detected(copy):
    text = (copy / "manifest.json").read_text()
    m = json.loads(text)
    assert m["config"]["seed"] == 5
    i = text.index('"seed": 5')
    flipped = text[: i + 8] + "7" + text[i + 9:]  # still valid JSON, another config
    assert json.loads(flipped)["config"]["seed"] == 7
    (copy / "manifest.json").write_text(flipped)
    with pytest.raises(ArtifactError) as e:
        load_artifacts(copy)
    assert (e.value.file, e.value.field) == ("manifest.json", "manifest_sha256")


def test_a_manifest_without_its_own_checksum_is_refused(copy):
    m = json.loads((copy / "manifest.json").read_text())
    del m["manifest_sha256"]
    (copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ArtifactError) as e:
        load_artifacts(copy)
    assert (e.value.file, e.value.field) == ("manifest.json", "manifest_sha256")


def _npy_header(shape, dtype="<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def test_a_zip_bomb_abps_npz_is_refused_before_it_is_inflated(copy):
    n = 128 << 20  # 128 MiB of zeros deflate to ~130 KB
    with zipfile.ZipFile(copy / "abps.npz", "w", zipfile.ZIP_DEFLATED) as zf:
        with zf.open("mu.npy", "w", force_zip64=True) as f:
            f.write(_npy_header((n // 8,)))
            zero = bytes(1 << 20)
            for _ in range(n >> 20):
                f.write(zero)
    size = (copy / "abps.npz").stat().st_size
    assert size < 2 << 20
    rehash(copy)
    with traced_peak() as peak, pytest.raises(ArtifactError, match="unpacks to") as e:
        load_artifacts(copy)
    assert (e.value.file, e.value.field) == ("abps.npz", "<npz>")
    assert peak[0] < 32 << 20, f"{peak[0]} bytes allocated before refusing"


def test_an_npy_header_declaring_more_than_its_member_holds_is_refused(copy):
    with zipfile.ZipFile(copy / "abps.npz", "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("mu.npy", _npy_header((10**12,)) + bytes(64))
    rehash(copy)
    with pytest.raises(ArtifactError, match=r"header declares shape \(1000000000000,\)") as e:
        load_artifacts(copy)
    assert (e.value.file, e.value.field) == ("abps.npz", "mu")


def test_a_huge_pomdpx_count_is_refused_before_its_names_are_made(tmp_path, bench_dir):
    text = (bench_dir / "Tiger.pomdpx").read_text(encoding="iso-8859-1")
    text = text.replace("<ValueEnum>tiger-left tiger-right</ValueEnum>", "<NumValues>10000000</NumValues>")
    p = _write(tmp_path, text, "big.pomdpx")
    with traced_peak() as peak, pytest.raises(ModelFormatError, match="declares 10000000 states") as e:
        load_model(p)
    assert e.value.line is not None and "allowed" in str(e.value)
    assert peak[0] < 16 << 20, f"{peak[0]} bytes allocated before refusing"


def test_float64_solvers_accept_what_float32_cannot_hold(tmp_path):
    import jax

    from fabric_jax.models.pomdp import float32_problems

    model = parse_pomdp(SMALL.replace("* 1\n", "* 1e308\n"))
    assert float32_problems(model)
    with jax.enable_x64(True):
        assert float32_problems(model) == []


@pytest.mark.parametrize("limit", ["12GiB", "2GB"])
def test_fabric_solve_refuses_a_million_belief_points_with_a_memory_estimate(bench_dir, tmp_path, capsys, limit):
    from fabric_jax.solvers.cli import main

    out = tmp_path / "h.policy"
    rc = main([str(bench_dir / "Hallway.pomdp"), "--belief-points", "1000000", "--memory-limit", limit,
               "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Hallway.pomdp" in err and "MiB" in err and ("exceeds" in err or "needs more than" in err)
    assert "RESOURCE_EXHAUSTED" not in err and not out.exists()
