"""Synthetic logs from a known model (uniformly random actions), for testing and benchmarking fitters."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax.learning.sequences import Sequences
from fabric_jax.models.pomdp import POMDP

__all__ = ["sample_sequences"]


def sample_sequences(key, model: POMDP, n: int, length: int) -> Sequences:
    """n labelled sequences of ``length`` steps with uniform random actions. states: (n, length + 1)."""
    m = model.as_jax()
    logT, logO = jnp.log(m.T + 1e-38), jnp.log(m.O + 1e-38)

    def one(k):
        k0, k1 = jax.random.split(k)
        s0 = jax.random.categorical(k0, jnp.log(m.b0 + 1e-38))

        def step(s, k):
            ka, ks, kz = jax.random.split(k, 3)
            a = jax.random.randint(ka, (), 0, m.T.shape[0])
            s2 = jax.random.categorical(ks, logT[a, s])
            z = jax.random.categorical(kz, logO[a, s2])
            return s2, (a, z, s2)

        _, (a, z, s) = jax.lax.scan(step, s0, jax.random.split(k1, length))
        return a, z, jnp.concatenate([s0[None], s])

    a, z, s = jax.jit(jax.vmap(one))(jax.random.split(key, n))
    return Sequences(actions=np.asarray(a, np.int32), obs=np.asarray(z, np.int32),
                     mask=np.ones((n, length), bool), states=np.asarray(s, np.int32))
