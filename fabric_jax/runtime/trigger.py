"""When the robot decides: a pure state machine over observations and a clock, and the queue.

Rules, checked in this order on each observation (the raw vector of observables):

1. ``warning`` rises (set now, not in the previous observation): an interrupt; the reason is
   ``"warning_cancel"`` while the robot moves (the runtime answers with an immediate cancel),
   ``"warning"`` otherwise.
2. a tray bit rises (``task_success``, ``task_fail``, ``subtask_success``, ``subtask_fail``):
   an interrupt, ``"tray_update"``.
3. the first observation since the start: ``"first_observation"``.
4. the recognised human action (the other bits: detected, looking around, grasp attempt,
   idle) differs from the previous observation's: ``"action_change"``.
5. ``timeout`` seconds (3 by default) since the last decision: ``"timeout"`` (also fired by
   ``on_timer`` when no observation arrives).

``DecisionQueue``: requests that arrive while a decision runs wait; the latest ordinary
request wins (an observation that triggers nothing still refreshes the waiting request's
observation), interrupts wait in arrival order and jump ahead of it; an interrupt drops the
older ordinary request that waits (the interrupt decides on a newer observation). Task
events (``"task_start"``, ``"task_end"``) queue with the interrupts, in arrival order.
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Sequence

__all__ = ["TriggerConfig", "TriggerState", "on_observation", "on_timer", "set_moving", "next_deadline",
           "INTERRUPTS", "Request", "DecisionQueue"]

INTERRUPTS = frozenset({"warning", "warning_cancel", "tray_update"})
EVENTS = frozenset({"task_start", "task_end"})  # queued like interrupts: never dropped, in order
_EPS = 1e-9  # seconds: a deadline computed as last + timeout is due at exactly that time
_TRAY = ("task_success", "task_fail", "subtask_success", "subtask_fail")


@dataclasses.dataclass(frozen=True)
class TriggerConfig:
    """Which positions of the observation vector are warnings / tray events / the recognised action."""

    warning: tuple[int, ...]
    tray: tuple[int, ...]
    action: tuple[int, ...]
    timeout: float = 3.0

    @classmethod
    def from_observables(cls, names: Sequence[str], timeout: float = 3.0) -> "TriggerConfig":
        names = list(names)
        w = tuple(i for i, n in enumerate(names) if n == "warning")
        tr = tuple(i for i, n in enumerate(names) if n in _TRAY)
        act = tuple(i for i in range(len(names)) if i not in w and i not in tr)
        if not timeout > 0:
            raise ValueError(f"timeout must be > 0 s, got {timeout}")
        return cls(w, tr, act, float(timeout))


@dataclasses.dataclass(frozen=True)
class TriggerState:
    """last_obs: the previous observation (None before the first); last_decision_t: seconds or None;
    moving: the robot is executing a motion."""

    last_obs: tuple[bool, ...] | None = None
    last_decision_t: float | None = None
    moving: bool = False


def _rose(cfg_idx, obs, prev) -> bool:
    return any(obs[i] and (prev is None or not prev[i]) for i in cfg_idx)


def on_observation(state: TriggerState, cfg: TriggerConfig, obs: Sequence[bool], t: float):
    """(new state, decide?, reason or None) for an observation at time t (seconds)."""
    obs = tuple(bool(x) for x in obs)
    prev = state.last_obs
    reason = None
    if _rose(cfg.warning, obs, prev):
        reason = "warning_cancel" if state.moving else "warning"
    elif _rose(cfg.tray, obs, prev):
        reason = "tray_update"
    elif prev is None:
        reason = "first_observation"
    elif any(obs[i] != prev[i] for i in cfg.action):
        reason = "action_change"
    elif state.last_decision_t is None or t - state.last_decision_t >= cfg.timeout - _EPS:
        reason = "timeout"
    new = dataclasses.replace(state, last_obs=obs, last_decision_t=t if reason else state.last_decision_t)
    return new, reason is not None, reason


def on_timer(state: TriggerState, cfg: TriggerConfig, t: float):
    """(new state, decide?, reason): a timeout decision if ``timeout`` s passed since the last decision."""
    if state.last_obs is not None and state.last_decision_t is not None and t - state.last_decision_t >= cfg.timeout - _EPS:
        return dataclasses.replace(state, last_decision_t=t), True, "timeout"
    return state, False, None


def next_deadline(state: TriggerState, cfg: TriggerConfig) -> float | None:
    """When ``on_timer`` will next fire (seconds), or None before the first observation."""
    if state.last_obs is None or state.last_decision_t is None:
        return None
    return state.last_decision_t + cfg.timeout


def set_moving(state: TriggerState, moving: bool) -> TriggerState:
    return dataclasses.replace(state, moving=bool(moving))


@dataclasses.dataclass
class Request:
    """A decision to make: the observation, its time, why, and when it was queued (monotonic s)."""

    obs: tuple[bool, ...]
    t: float
    reason: str
    queued_at: float = 0.0

    @property
    def interrupt(self) -> bool:
        return self.reason in INTERRUPTS or self.reason in EVENTS


class DecisionQueue:
    """Interrupts first (FIFO), then the single latest ordinary request."""

    def __init__(self):
        self._interrupts: collections.deque[Request] = collections.deque()
        self._latest: Request | None = None

    def push(self, req: Request) -> None:
        if req.interrupt:
            self._interrupts.append(req)
            self._latest = None  # older than the interrupt, whose decision supersedes it
        else:
            self._latest = req

    def refresh(self, obs, t) -> None:
        """A non-triggering observation: the waiting ordinary request decides on it instead."""
        if self._latest is not None:
            self._latest = dataclasses.replace(self._latest, obs=tuple(obs), t=t)

    def pop(self) -> Request | None:
        if self._interrupts:
            return self._interrupts.popleft()
        req, self._latest = self._latest, None
        return req

    def __len__(self) -> int:
        return len(self._interrupts) + (self._latest is not None)
