"""Padded batches of logged interaction sequences, the common input of every fitter.

A batch of N sequences of at most L steps: ``actions[N, L]`` (the action taken at
step t), ``obs[N, L]`` (the observation class received after it), optionally
``states[N, L + 1]`` (the labelled state before step 0 and after each step) and
``mask[N, L]`` (True for real steps; padding is False and never counts).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fabric_jax import struct

__all__ = ["Sequences", "make_sequences", "concat_sequences", "take"]


@struct.dataclass
class Sequences:
    """A padded batch of N sequences of at most L steps (see the module docstring)."""

    actions: Any  # (N, L) int32
    obs: Any  # (N, L) int32
    mask: Any  # (N, L) bool
    states: Any = None  # (N, L + 1) int32 or None

    @property
    def n(self) -> int:
        return int(np.shape(self.actions)[0])

    @property
    def length(self) -> int:
        return int(np.shape(self.actions)[1])

    @property
    def n_steps(self) -> int:
        return int(np.asarray(self.mask).sum())


def make_sequences(
    actions: list, obs: list, states: list | None = None, *, n_actions: int, n_obs: int,
    n_states: int | None = None, source: str = "sequences",
) -> Sequences:
    """Pad variable-length sequences into a ``Sequences`` batch, refusing bad input.

    actions[i], obs[i]: length-L_i integer sequences; states[i]: length L_i + 1 (optional).
    Errors name the sequence index, the step and the bad value.
    """
    if len(actions) == 0:
        raise ValueError(f"{source}: no sequences given (empty input)")
    if len(actions) != len(obs):
        raise ValueError(f"{source}: {len(actions)} action sequences but {len(obs)} observation sequences")
    if states is not None and len(states) != len(actions):
        raise ValueError(f"{source}: {len(actions)} action sequences but {len(states)} state sequences")
    lengths = []
    for i, (a, z) in enumerate(zip(actions, obs)):
        if len(a) != len(z):
            raise ValueError(f"{source}: sequence {i} has {len(a)} actions but {len(z)} observations")
        if len(a) == 0:
            raise ValueError(f"{source}: sequence {i} is empty")
        if states is not None and len(states[i]) != len(a) + 1:
            raise ValueError(
                f"{source}: sequence {i} has {len(states[i])} states for {len(a)} steps (expected {len(a) + 1})")
        _check_range(source, i, "action", a, n_actions)
        _check_range(source, i, "observation", z, n_obs)
        if states is not None:
            if n_states is None:
                raise ValueError(f"{source}: n_states is needed with labelled states")
            _check_range(source, i, "state", states[i], n_states)
        lengths.append(len(a))
    N, L = len(actions), max(lengths)
    A = np.zeros((N, L), np.int32)
    Z = np.zeros((N, L), np.int32)
    M = np.zeros((N, L), bool)
    S = None if states is None else np.zeros((N, L + 1), np.int32)
    for i, n in enumerate(lengths):
        A[i, :n] = actions[i]
        Z[i, :n] = obs[i]
        M[i, :n] = True
        if S is not None:
            S[i, : n + 1] = states[i]
    return Sequences(actions=A, obs=Z, mask=M, states=S)


def _check_range(source, i, what, seq, n):
    arr = np.asarray(seq)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"{source}: sequence {i} has non-integer {what} values ({arr.dtype})")
    bad = np.nonzero((arr < 0) | (arr >= n))[0]
    if bad.size:
        t = int(bad[0])
        raise ValueError(f"{source}: sequence {i} step {t}: unknown {what} {int(arr[t])} (expected 0..{n - 1})")


def concat_sequences(batches: list[Sequences]) -> Sequences:
    """One batch from several (padded to the longest); states kept only if every batch has them."""
    if not batches:
        raise ValueError("concat_sequences: no batches")
    L = max(b.length for b in batches)
    with_states = all(b.states is not None for b in batches)

    def pad(x, n, fill=0):
        x = np.asarray(x)
        return np.pad(x, ((0, 0), (0, n - x.shape[1])), constant_values=fill)

    return Sequences(
        actions=np.concatenate([pad(b.actions, L) for b in batches]).astype(np.int32),
        obs=np.concatenate([pad(b.obs, L) for b in batches]).astype(np.int32),
        mask=np.concatenate([pad(b.mask, L, False) for b in batches]).astype(bool),
        states=np.concatenate([pad(b.states, L + 1) for b in batches]).astype(np.int32) if with_states else None,
    )


def take(seqs: Sequences, idx) -> Sequences:
    """The sequences at ``idx`` (numpy indexing)."""
    idx = np.asarray(idx)
    return Sequences(actions=np.asarray(seqs.actions)[idx], obs=np.asarray(seqs.obs)[idx],
                     mask=np.asarray(seqs.mask)[idx],
                     states=None if seqs.states is None else np.asarray(seqs.states)[idx])
