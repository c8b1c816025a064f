"""fabric_jax.struct: frozen pytree dataclasses (data fields are leaves, static fields are treedef
metadata), replace, and a jitted function over a converted container that compiles once per shape."""

import dataclasses
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax import struct
from fabric_jax.models.generators import random_sparse
from fabric_jax.solvers.belief import belief_update


@struct.dataclass
class _Box:
    x: Any  # (N,) float
    y: Any = None  # (N,) float or None
    name: str = struct.static_field(default="box")


def test_fields_split_into_leaves_and_metadata():
    b = _Box(x=jnp.arange(3.0), y=jnp.ones(3), name="a")
    leaves, treedef = jax.tree_util.tree_flatten(b)
    assert len(leaves) == 2 and "a" in str(treedef)
    back = jax.tree_util.tree_unflatten(treedef, leaves)
    assert back.name == "a" and np.array_equal(back.x, b.x)
    # a None data field is an empty subtree, not a leaf
    assert len(jax.tree_util.tree_leaves(_Box(x=jnp.zeros(2)))) == 1
    assert [f.name for f in dataclasses.fields(_Box) if struct.is_static(f)] == ["name"]


def test_frozen_and_replace():
    b = _Box(x=jnp.zeros(2))
    with pytest.raises(dataclasses.FrozenInstanceError):
        b.x = jnp.ones(2)
    c = b.replace(name="c")
    assert c.name == "c" and b.name == "box" and c.x is b.x


def test_static_field_change_retraces_data_change_does_not():
    traces = []

    @jax.jit
    def f(b):
        traces.append(b.name)
        return b.x * 2

    f(_Box(x=jnp.zeros(3)))
    f(_Box(x=jnp.ones(3)))  # new data, same shapes and metadata: the cached program
    assert traces == ["box"]
    f(_Box(x=jnp.ones(3), name="other"))  # metadata is part of the cache key
    assert traces == ["box", "other"]


def test_jitted_belief_update_over_models_compiles_once():
    # POMDP is a struct dataclass: equal shapes and names reuse one compile across models
    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(model, belief):
        return belief_update(model, belief, 0, 1)

    chex.clear_trace_counter()
    for seed in range(3):
        m = random_sparse(4, 2, 3, seed=seed).as_jax()
        m = m.replace(name="random")  # the generator names models by size only; keep metadata equal
        step(m, m.b0)
    with pytest.raises(AssertionError):
        step(m.replace(name="renamed"), m.b0)  # a new treedef traces again, past the limit


def test_take_indexes_every_leaf_on_the_host_and_optionally_gives_device_arrays():
    import jax
    import numpy as np

    from fabric_jax.struct import take

    tree = {"a": jax.numpy.arange(12.0).reshape(4, 3), "b": (np.arange(4), jax.numpy.ones((4, 2, 2)))}
    one = take(tree, 2)
    assert isinstance(one["a"], np.ndarray) and one["a"].tolist() == [6.0, 7.0, 8.0] and one["b"][0] == 2
    some = take(tree, [3, 0], device=True)
    assert all(isinstance(x, jax.Array) for x in jax.tree_util.tree_leaves(some))
    assert some["a"].shape == (2, 3) and some["b"][0].tolist() == [3, 0] and some["b"][1].shape == (2, 2, 2)
    np.testing.assert_array_equal(some["a"], np.asarray(tree["a"])[[3, 0]])
