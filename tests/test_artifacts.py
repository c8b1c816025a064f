"""Export directories: round trip, atomic writes, and refusal of every kind of corruption."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from fabric_jax.artifacts import SCHEMA_VERSION, ArtifactError, export_artifacts, load_artifacts
from fabric_jax.artifacts.export import manifest_digest
from fabric_jax.runtime.synthetic import random_abps, random_coding, random_library_entry, write_random_export
from tests.export_helpers import copy_export, rehash

FILES = ["manifest.json", "library.json", "models.npz", "policies.npz", "abps.json", "abps.npz", "coding.json"]


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    return write_random_export(tmp_path_factory.mktemp("exp") / "export", seed=3)


@pytest.fixture()
def copy(export, tmp_path):
    return copy_export(export, tmp_path)


def test_round_trip_preserves_arrays_names_and_config(tmp_path):
    rng = np.random.default_rng(0)
    lib = [random_library_entry(rng, n) for n in ("a", "b")]
    abps = random_abps(rng, ["a", "b"], n_types=3)
    out = export_artifacts(tmp_path / "e", library=lib, abps=abps, config={"x": 1, "nested": {"y": [1, 2]}},
                           coding=random_coding())
    art = load_artifacts(out)
    assert art.names == ("a", "b")
    for (_, m, p), mt, pt in zip(lib, art.models, art.policies):
        np.testing.assert_array_equal(mt.T, m.T)
        np.testing.assert_array_equal(mt.O, m.O)
        np.testing.assert_array_equal(pt.alphas, p.alphas)
        np.testing.assert_array_equal(pt.actions, p.actions)
        np.testing.assert_array_equal(pt.valid, p.valid)
        assert mt.states == m.states and mt.actions == m.actions and pt.action_names == m.actions
    np.testing.assert_array_equal(art.abps["mu"], abps["mu"])
    np.testing.assert_allclose(art.abps["obs_log_probs"], abps["obs_log_probs"])
    assert art.abps["hazard"] == 0.05
    assert art.type_names == tuple(abps["type_names"])
    assert art.config == {"x": 1, "nested": {"y": [1, 2]}}
    assert art.manifest["schema_version"] == SCHEMA_VERSION
    assert set(art.manifest["files"]) == set(FILES) - {"manifest.json"}
    assert art.coding.class_of_code.shape == (512,)


def test_as_pytrees_gives_pomdp_and_policy(export):
    from fabric_jax.models.pomdp import POMDP, validate
    from fabric_jax.solvers.policy import Policy

    art = load_artifacts(export, as_pytrees=True)
    assert isinstance(art.models[0], POMDP) and isinstance(art.policies[0], Policy)
    assert validate(art.models[0]) == []


def test_loading_does_not_import_jax(export):
    code = f"import fabric_jax.artifacts as a, sys; a.load_artifacts({str(export)!r}); assert 'jax' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_existing_directory_is_not_overwritten_unless_asked(export, tmp_path):
    with pytest.raises(FileExistsError):
        write_random_export(export, seed=1)
    out = write_random_export(tmp_path / "e", seed=1)
    out = write_random_export(out, seed=2, overwrite=True)
    assert load_artifacts(out).config["seed"] == 2
    assert [p.name for p in tmp_path.iterdir()] == ["e"]


def test_failed_export_leaves_no_partial_directory(tmp_path):
    rng = np.random.default_rng(0)
    lib = [random_library_entry(rng, "a")]
    abps = random_abps(rng, ["a"], n_types=2)
    abps["sigma"] = -abps["sigma"]  # refused by the read-back check, after all files were written
    with pytest.raises(ArtifactError, match="sigma"):
        export_artifacts(tmp_path / "e", library=lib, abps=abps, config={})
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(TypeError):  # a config that is not JSON fails before anything is written
        export_artifacts(tmp_path / "e", library=lib, abps=random_abps(rng, ["a"], 2), config={"f": object()})
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", FILES)
def test_flipped_byte_is_refused_naming_the_file(copy, name):
    f = copy / name
    b = bytearray(f.read_bytes())
    b[len(b) // 2] ^= 0x55
    f.write_bytes(bytes(b))
    with pytest.raises(ArtifactError) as e:
        load_artifacts(copy)
    assert e.value.file == name
    assert name in str(e.value)
    if name != "manifest.json":
        assert e.value.field == "sha256"


@pytest.mark.parametrize("name", FILES)
def test_truncated_file_is_refused_naming_the_file(copy, name):
    f = copy / name
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(ArtifactError) as e:
        load_artifacts(copy)
    assert e.value.file == name
    if name != "manifest.json":
        assert e.value.field == "bytes" and "truncated" in str(e.value)


@pytest.mark.parametrize("name", FILES)
def test_deleted_file_is_refused_naming_the_file(copy, name):
    (copy / name).unlink()
    with pytest.raises(ArtifactError, match="missing") as e:
        load_artifacts(copy)
    assert e.value.file == name


def test_other_schema_version_is_refused(copy):
    m = json.loads((copy / "manifest.json").read_text())
    m["schema_version"] = SCHEMA_VERSION + 1
    (copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ArtifactError, match="schema_version") as e:
        load_artifacts(copy)
    assert e.value.file == "manifest.json" and e.value.field == "schema_version"


def test_missing_manifest_field_is_named(copy):
    m = json.loads((copy / "manifest.json").read_text())
    del m["config"]
    (copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ArtifactError) as e:
        load_artifacts(copy)
    assert (e.value.file, e.value.field) == ("manifest.json", "config")


def _rewrite_npz(path, name, **changes):
    with np.load(path / name) as z:
        d = {k: z[k] for k in z.files}
    d.update(changes)
    np.savez(path / name, **d)
    rehash(path)


@pytest.mark.parametrize(
    "file, key, value, pattern",
    [
        ("models.npz", "0.T", np.full((5, 12, 12), 0.5), "sums to"),
        ("models.npz", "1.O", np.ones((5, 11, 14)) / 14, "shape"),
        ("models.npz", "0.b0", np.full(12, np.nan), "non-finite"),
        ("policies.npz", "2.alphas", np.zeros((40, 11)), "shape"),
        ("policies.npz", "0.actions", np.full(40, 7, np.int32), "outside"),
        ("policies.npz", "0.valid", np.zeros(40, bool), "no valid"),
        ("abps.npz", "mu", np.zeros((16, 3)), "shape"),
        ("abps.npz", "obs_log_probs", np.zeros((4, 16, 64)), "sums to"),
    ],
)
def test_bad_content_with_valid_checksums_names_file_and_field(copy, file, key, value, pattern):
    _rewrite_npz(copy, file, **{key: value})
    with pytest.raises(ArtifactError, match=pattern) as e:
        load_artifacts(copy)
    assert (e.value.file, e.value.field) == (file, key)


def test_bad_json_content_names_field(copy):
    lib = json.loads((copy / "library.json").read_text())
    lib["entries"][1]["model"]["states"] = ["only", "two"]
    (copy / "library.json").write_text(json.dumps(lib))
    c = json.loads((copy / "coding.json").read_text())
    c["class_of_code"][5] = 99
    (copy / "coding.json").write_text(json.dumps(c))
    rehash(copy)
    with pytest.raises(ArtifactError) as e:
        load_artifacts(copy)
    assert (e.value.file, e.value.field) == ("library.json", "entries[1].model.states")
    lib["entries"][1]["model"]["states"] = [f"s{i}" for i in range(12)]
    (copy / "library.json").write_text(json.dumps(lib))
    rehash(copy)
    with pytest.raises(ArtifactError, match=r"\[0, 14\)") as e:
        load_artifacts(copy)
    assert (e.value.file, e.value.field) == ("coding.json", "class_of_code")


def test_unlisted_path_in_manifest_is_refused(copy):
    m = json.loads((copy / "manifest.json").read_text())
    m["files"]["../escape"] = {"sha256": "0" * 64, "bytes": 1}
    m["manifest_sha256"] = manifest_digest(m)
    (copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ArtifactError, match="plain file name"):
        load_artifacts(copy)
    assert os.path.isdir(copy)
