"""fabric_jax.jitcache: the disk cache of traced programs gives jax.jit's results, skips tracing when warm, and
recomputes when the key changes or an entry is bad (never a wrong result)."""

from __future__ import annotations

import logging
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax import jitcache

TRACES = []


class Out(NamedTuple):
    y: jax.Array
    total: jax.Array


def _body(x, w, scale, mode="sum"):
    TRACES.append(mode)  # runs once per trace
    y = x * w * scale
    return Out(y=y, total=y.sum() if mode == "sum" else y.max())


@pytest.fixture()
def cache_dir(tmp_path):
    before = jitcache.directory()
    jitcache.configure(tmp_path)
    yield tmp_path
    jitcache.configure(before)


def _fresh():
    """A new wrapper of the same function: what a new process has (no in-memory programs)."""
    return jitcache.jit(_body, static_argnames=("scale", "mode"))


def _args():
    return jnp.arange(6.0).reshape(2, 3), np.full((3,), 2.0, np.float32)


def test_same_results_and_a_warm_call_does_not_trace(cache_dir):
    x, w = _args()
    ref = jax.jit(_body, static_argnames=("scale", "mode"))(x, w, scale=1.5)
    TRACES.clear()
    a = _fresh()(x, w, scale=1.5)
    assert len(TRACES) == 1 and len(list(cache_dir.glob("*.jexp"))) == 1
    b = _fresh()(x, w, scale=1.5)  # from the file: not traced again
    assert len(TRACES) == 1
    for r in (a, b):
        assert isinstance(r, Out)
        np.testing.assert_array_equal(np.asarray(r.y), np.asarray(ref.y))
        np.testing.assert_array_equal(np.asarray(r.total), np.asarray(ref.total))


def test_a_changed_key_recomputes(cache_dir, monkeypatch):
    x0, w0 = _args()
    _fresh()(x0, w0, scale=1.5)
    changes = {"static value": dict(scale=2.5), "static string": dict(mode="max"),
               "shape": dict(x=jnp.arange(9.0).reshape(3, 3)), "dtype": dict(w=w0.astype(np.float16)), "code": {}}
    for n, (change, kw) in enumerate(changes.items(), start=2):
        if change == "code":
            monkeypatch.setattr(jitcache, "package_hash", lambda: "another version of the package")
        x, w = kw.pop("x", x0), kw.pop("w", w0)
        kw = {"scale": 1.5, **kw}
        TRACES.clear()
        got = _fresh()(x, w, **kw)
        assert len(TRACES) == 1, f"{change}: a changed key must trace again"
        want = jax.jit(_body, static_argnames=("scale", "mode"))(x, w, **kw)
        np.testing.assert_array_equal(np.asarray(got.total), np.asarray(want.total))
        assert len(list(cache_dir.glob("*.jexp"))) == n, change


def test_a_bad_entry_is_refused_recomputed_and_rewritten(cache_dir, caplog):
    x, w = _args()
    _fresh()(x, w, scale=3.0)
    (other,) = cache_dir.glob("*.jexp")
    _fresh()(x, w, scale=1.5)
    (path,) = set(cache_dir.glob("*.jexp")) - {other}
    good = path.read_bytes()
    damages = {"truncated": good[: len(good) // 2], "flipped byte": good[:-10] + bytes([good[-10] ^ 0xFF]) + good[-9:],
               "not an entry": b"hello", "another key's entry": other.read_bytes()}
    for damage, blob in damages.items():
        path.write_bytes(blob)
        with pytest.raises(jitcache.CacheError, match=path.name):
            jitcache.read_entry(path, "the key")
        TRACES.clear()
        rejected = jitcache.stats()["rejected"]
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="fabric_jax.jitcache"):
            got = _fresh()(x, w, scale=1.5)
        assert jitcache.stats()["rejected"] == rejected + 1 and path.name in caplog.text, damage
        assert len(TRACES) == 1, damage
        np.testing.assert_array_equal(np.asarray(got.total), np.float32(30.0 * 1.5))
        TRACES.clear()
        _fresh()(x, w, scale=1.5)  # rewritten: warm again
        assert TRACES == [], damage


def test_off_inside_a_trace_or_with_an_unkeyable_static(cache_dir):
    x, w = _args()
    f = jitcache.jit(lambda x, w, fn: fn(x * w), static_argnames=("fn",))
    np.testing.assert_array_equal(np.asarray(f(x, w, fn=jnp.sum)), np.asarray((x * w).sum()))
    g = _fresh()
    out = jax.jit(lambda x: g(x, w, scale=2.0).total)(x)  # traced through inline
    np.testing.assert_array_equal(np.asarray(out), np.float32(60.0))
    assert list(cache_dir.glob("*.jexp")) == []
    jitcache.configure(None)
    _fresh()(x, w, scale=2.0)
    assert list(cache_dir.glob("*.jexp")) == []


def test_the_pipeline_turns_it_on_under_the_compile_cache_and_restores_it(tmp_path, monkeypatch):
    from pipelines.app import traced_program_cache

    monkeypatch.setenv("FABRIC_JAX_CACHE", str(tmp_path))
    before = jitcache.directory()
    with traced_program_cache(True):
        assert jitcache.directory() == tmp_path / "traced"
    assert jitcache.directory() == before
    with traced_program_cache(False):
        assert jitcache.directory() is None
    monkeypatch.setenv("FABRIC_JAX_CACHE", "")
    with traced_program_cache(True):
        assert jitcache.directory() is None
