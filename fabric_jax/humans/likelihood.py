"""Validation by likelihood: how likely observation sequences are under each human type.

Observation model of a human (``emission_table``): at each decision step the human's
action ``a`` and next state ``s'`` produce the 9 observables of
``fabric_jax.models.observations.OBSERVABLES`` (packed by its ``encode``):

- the gesture is recognised correctly with probability ``accuracy``, else as one of the
  other four actions uniformly (walkAway is recognised as "human not detected");
- human_detected = gesture != walkAway and s' != Recovery; when not detected, no gesture bit;
- looking_around / grasp_attempt / warning / idle = the recognised gesture;
- subtask_success = s' == GlobalSuccess, subtask_fail = s' == GlobalFail; task_success and
  task_fail stay 0 (they are task-level events of the environment);
- then every bit flips independently with probability ``bit_noise`` (so every code has
  positive probability and real logs never score -inf).

The likelihood of a sequence of codes under a type is the forward algorithm over the
human's hidden state in the Markov chain induced by the type's noisy policy (mixing over
its action distribution) and the robot's actions (given, default idle), accumulated as a
sum of log normalisers (scaled forward = log-space likelihood, no underflow).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax.humans import spec
from fabric_jax.humans.model import HumanParams, HumanState, human_step, initial_state
from fabric_jax.humans.spec import A, S
from fabric_jax.models.observations import N_CODES, OBSERVABLES

__all__ = ["EmissionConfig", "emission_table", "simulate", "sequence_loglik", "sequence_loglik_one",
           "likelihood_matrix", "DEFAULT_ROBOT_PROBS"]

_BIT = {n: i for i, n in enumerate(OBSERVABLES)}
# Robot actions for validation rollouts (idle, grasp, cancel, point, graspPlanning).
DEFAULT_ROBOT_PROBS = (0.5, 0.15, 0.1, 0.15, 0.1)


@dataclasses.dataclass(frozen=True)
class EmissionConfig:
    """Recognition noise: gesture ``accuracy`` in (0, 1]; per-bit flip probability ``bit_noise`` in [0, 0.5)."""

    accuracy: float = 0.9
    bit_noise: float = 0.01

    def __post_init__(self):
        if not 0 < self.accuracy <= 1:
            raise ValueError(f"EmissionConfig.accuracy is {self.accuracy} (expected in (0, 1])")
        if not 0 <= self.bit_noise < 0.5:
            raise ValueError(f"EmissionConfig.bit_noise is {self.bit_noise} (expected in [0, 0.5))")


def _clean_bits() -> np.ndarray:
    """bits[g, s', i]: the noiseless observables for recognised gesture g and next state s'."""
    bits = np.zeros((A, S, len(OBSERVABLES)), bool)
    gesture_bit = {"graspAttempt": "grasp_attempt", "lookAround": "looking_around", "idle": "idle",
                   "warnRobot": "warning"}
    for g, gname in enumerate(spec.HUMAN_ACTIONS):
        for s, sname in enumerate(spec.HUMAN_STATES):
            detected = gname != "walkAway" and sname != "Recovery"
            bits[g, s, _BIT["human_detected"]] = detected
            if detected and gname in gesture_bit:
                bits[g, s, _BIT[gesture_bit[gname]]] = True
            bits[g, s, _BIT["subtask_success"]] = sname == "GlobalSuccess"
            bits[g, s, _BIT["subtask_fail"]] = sname == "GlobalFail"
    return bits


@functools.lru_cache(maxsize=16)
def _emission_np(config: EmissionConfig) -> np.ndarray:
    clean = _clean_bits().astype(np.int64)  # (A, S, 9)
    codes = np.arange(N_CODES)
    zbits = (codes[:, None] >> np.arange(len(OBSERVABLES))) & 1  # (512, 9)
    eps = config.bit_noise
    agree = clean[:, :, None, :] == zbits[None, None, :, :]  # (G, S, 512, 9)
    p_code = np.prod(np.where(agree, 1 - eps, eps), axis=-1)  # (G, S, 512)
    C = np.full((A, A), (1 - config.accuracy) / (A - 1))
    np.fill_diagonal(C, config.accuracy)
    return np.einsum("ag,gsz->asz", C, p_code)


def emission_table(config: EmissionConfig = EmissionConfig()):
    """E[a, s', z] = P(code z | human action a, next state s'), shape (A, S, 512) float32."""
    return jnp.asarray(_emission_np(config), jnp.float32)


@functools.partial(jax.jit, static_argnames=("emission",))
def simulate(key, params: HumanParams, robot_actions, emission: EmissionConfig = EmissionConfig(),
             state: HumanState | None = None):
    """Roll one human for L steps against given robot actions (L,) int.

    Returns ``(states (L,), actions (L,), codes (L,), final HumanState)``; ``states[t]`` is the
    state after step t and ``codes[t]`` the observation code it emits. Pure; vmap over keys/params.
    """
    E = emission_table(emission)
    state = initial_state() if state is None else state

    def body(st, x):
        k, r = x
        k_step, k_obs = jax.random.split(k)
        st2, a = human_step(k_step, params, st, r)
        z = jax.random.categorical(k_obs, jnp.log(E[a, st2.s])).astype(jnp.int32)
        return st2, (st2.s, a, z)

    keys = jax.random.split(key, robot_actions.shape[0])
    final, (ss, aa, zz) = jax.lax.scan(body, state, (keys, jnp.asarray(robot_actions, jnp.int32)))
    return ss, aa, zz, final


def sequence_loglik_one(params: HumanParams, codes, mask, robot_actions, E):
    """log P(codes | type) of one sequence by the forward algorithm; () float32, -inf if impossible.

    params: one unbatched type; codes, mask, robot_actions: (L,) (masked-out steps are skipped);
    E: (S, A, n_codes) emission table (``emission_table``). Differentiable in params; vmappable.
    """
    restart = params.rules.restart_on_terminal
    b0 = jnp.zeros(S, jnp.float32).at[spec.state("TaskHuman")].set(1.0)
    gs, gf, th = spec.state("GlobalSuccess"), spec.state("GlobalFail"), spec.state("TaskHuman")

    def body(carry, x):
        alpha, ll = carry
        z, m, r = x
        a1 = alpha
        if restart:
            a1 = a1.at[th].add(a1[gs] + a1[gf]).at[gs].set(0.0).at[gf].set(0.0)
        move = jax.nn.one_hot(params.pre[r], S, dtype=a1.dtype)  # (S, S): s -> state acted in
        a_eff = a1 @ move
        joint = jnp.einsum("u,ua,aut,at->at", a_eff, params.pi, params.T_r[r], E[:, :, z])
        c = joint.sum()
        new = jnp.where(c > 0, joint.sum(0) / jnp.where(c > 0, c, 1.0), alpha)
        log_c = jnp.where(c > 0, jnp.log(jnp.where(c > 0, c, 1.0)), -jnp.inf)
        return (jnp.where(m, new, alpha), jnp.where(m, ll + log_c, ll)), None

    (_, ll), _ = jax.lax.scan(body, (b0, jnp.float32(0.0)), (codes, mask, robot_actions))
    return ll


@functools.partial(jax.jit, static_argnames=("emission",))
def _loglik_matrix(params, codes, mask, robot_actions, emission):
    E = emission_table(emission)
    per_seq = jax.vmap(sequence_loglik_one, in_axes=(None, 0, 0, 0, None))
    return jax.vmap(per_seq, in_axes=(0, None, None, None, None), out_axes=1)(params, codes, mask, robot_actions, E)


def sequence_loglik(types: HumanParams, obs_codes, mask=None, robot_actions=None,
                    emission: EmissionConfig = EmissionConfig()):
    """log P(codes | type) for N sequences under each of the stacked types: (N, n_types) float32.

    obs_codes: (N, L) int 9-bit codes; mask: (N, L) bool, False = padding (default all True);
    robot_actions: (N, L) int robot action before each observation (default idle).
    Each sequence starts with the human in TaskHuman, with the history baked into ``types``.
    """
    codes = np.asarray(obs_codes) if not isinstance(obs_codes, jax.Array) else obs_codes
    if codes.ndim != 2:
        raise ValueError(f"sequence_loglik: obs_codes of shape {codes.shape} (expected (N, L))")
    if not isinstance(codes, jax.core.Tracer):
        c = np.asarray(codes)
        bad = np.argwhere((c < 0) | (c >= N_CODES))
        if len(bad):
            i, t = bad[0]
            raise ValueError(f"sequence_loglik: obs_codes[{i}, {t}] = {c[i, t]} (expected a code in [0, {N_CODES}))")
    mask = jnp.ones(codes.shape, bool) if mask is None else jnp.asarray(mask, bool)
    ra = jnp.zeros(codes.shape, jnp.int32) if robot_actions is None else jnp.asarray(robot_actions, jnp.int32)
    if mask.shape != codes.shape or ra.shape != codes.shape:
        raise ValueError(f"sequence_loglik: mask {mask.shape} / robot_actions {ra.shape} must match obs_codes {codes.shape}")
    if np.ndim(types.pi) != 3:
        raise ValueError("sequence_loglik: types must be stacked HumanParams (leading type axis)")
    return _loglik_matrix(types, jnp.asarray(codes, jnp.int32), mask, ra, emission)


def likelihood_matrix(key, true_types: HumanParams, model_types: HumanParams | None = None, n_seq: int = 32,
                      length: int = 30, robot_probs=DEFAULT_ROBOT_PROBS,
                      emission: EmissionConfig = EmissionConfig()):
    """Simulate ``n_seq`` sequences of each true type and score them under every model type.

    Returns ``(M, ll)``: ``M[i, j]`` = mean log-likelihood (per sequence) of type i's sequences
    under model j, shape (n_true, n_model); ``ll`` (n_true, n_seq, n_model) per sequence.
    Robot actions are drawn i.i.d. from ``robot_probs`` (shared by simulation and scoring).
    """
    model_types = true_types if model_types is None else model_types
    n_true = np.shape(true_types.pi)[0]
    k_r, k_h = jax.random.split(key)
    p = jnp.asarray(robot_probs, jnp.float32)
    ra = jax.random.categorical(k_r, jnp.log(p / p.sum()), shape=(n_true, n_seq, length)).astype(jnp.int32)
    keys = jax.random.split(k_h, n_true * n_seq).reshape(n_true, n_seq, -1)
    sim = jax.vmap(jax.vmap(lambda k, prm, r: simulate(k, prm, r, emission)[2], in_axes=(0, None, 0)),
                   in_axes=(0, 0, 0))
    codes = sim(keys, true_types, ra)  # (n_true, n_seq, L)
    flat = codes.reshape(n_true * n_seq, length)
    ll = sequence_loglik(model_types, flat, None, ra.reshape(n_true * n_seq, length), emission)
    ll = ll.reshape(n_true, n_seq, -1)
    return ll.mean(axis=1), ll
