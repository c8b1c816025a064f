"""Config schemas of the calibration (``calibrate``) and fidelity (``fidelity``) sections.

Kept apart from ``pipelines.config`` (which adds them to ``Config``); ``check`` names every bad key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

__all__ = ["CalibrateConf", "FidelityConf", "check", "DEFAULT_BOUNDS", "HUMAN_KEYS"]

#: Free parameters of the default calibration: EnvParams paths (``fabric_jax.fidelity.calibration.ParamSpace``)
DEFAULT_BOUNDS = {
    "event.wait_time": [5.0, 60.0],
    "same_action_timeout": [1.0, 6.0],
    "event.robot_grasp_median": [1.0, 8.0],
    "robot_grasp_success": [0.5, 1.0],
    "p_miss[0]": [0.0, 0.2],
    "p_miss[1]": [0.0, 0.5],
    "p_miss[2]": [0.0, 0.5],
    "p_miss[3]": [0.0, 0.5],
    "p_miss[4]": [0.0, 0.5],
    "p_false[1]": [0.0, 0.2],
    "p_false[3]": [0.0, 0.1],
    "p_false[4]": [0.0, 0.3],
    "robot_effect_prob[4]": [0.0, 1.0],  # graspPlanning prompts the human (to Evaluating)
    "plan_answer[0]": [0.0, 1.0],  # a beginner answers graspPlanning by going on itself (else leaves it to the robot)
    "event.hand_speed_lo": [0.15, 0.6],  # m/s at expertise 0
    "event.hand_speed_hi": [0.4, 1.2],  # m/s at expertise 1
    "event.log_median[0]": [0.0, 2.5],  # graspAttempt: log of the median duration (s) at the reference speed
    "event.log_median[1]": [-0.5, 2.0],  # lookAround
    "event.log_median[3]": [-0.5, 2.5],  # walkAway
}


@dataclass
class CalibrateConf:
    """``python -m pipelines.calibrate``: fit EnvParams so the simulation study matches the original's models."""

    n_samples: int = 256  # settings per search round (one batched call)
    n_rounds: int = 3  # rounds; the box shrinks around the best point by ``shrink`` per round
    shrink: float = 0.5
    surrogate: bool = True  # also try the minimiser of a quadratic surrogate (optax) each round
    n_tasks: int = 20  # packages per (policy, type, seed) during the search
    n_seeds: int = 2
    final_tasks: int = 200  # packages per (policy, type, seed) when the best and the base settings are re-measured
    final_seeds: int = 4
    final_top: int = 6  # the search's best settings re-measured at the final size (with the base)
    max_steps: int = 24  # decision steps per package
    chunk: int = 64  # settings per jitted call
    w_rank: float = 0.5  # loss = TV_fit + w_rank (1 - Spearman_fit) / 2 + w_mu |mu - mu_ref| / sd
    w_mu: float = 0.02  # the scale of the means is no target; a small weight keeps it from drifting
    # + w_order (max(0, random - base) / sd + max(0, reactive-best types - 1) / T): keeps the study's orderings
    w_order: float = 2.0
    # fit on the fit cells whose reference holds no defective task of the original's run (reference_defects)
    skip_defective: bool = True
    start: str = "default"  # default | calibrated (the shipped calibration as the base setting) | a calibration file
    write_package: bool = False  # also write the result as the package's shipped calibration
    bounds: dict = field(default_factory=lambda: dict(DEFAULT_BOUNDS))
    # the humans fitted for: overrides of sim.study.simulation_human_config (keys HUMAN_KEYS); {} = the study's
    humans: dict = field(default_factory=dict)
    ship: str = "choice"  # choice (choose_final among the search's best and the start) | start (the start, re-measured)


#: The keys ``calibrate.humans`` may override (``fabric_jax.sim.study.simulation_human_config``'s arguments).
HUMAN_KEYS = ("temperature", "epsilon", "horizon", "leaf", "belief_weight", "sampler_min_without_taskrobot",
              "sensing_rules",  # a list of R1, R2, R3 (sim.study.SENSING_RULE_FIELDS)
              "takeover_ends_on_human_success",
              "action_prior")  # humans acting on the original's logged actions (sim.study.SIM_LOGGED_HUMANS)


@dataclass
class FidelityConf:
    """Stage ``fidelity``: ours vs the original side by side, every issue-14 target marked met or not."""

    simulation: bool = True  # measure the simulation study (solves its 13 POMDPs)
    sim_tasks: int = 200  # packages per (policy, type, seed): 800 per cell, the benchmark's size
    sim_seeds: int = 4
    max_steps: int = 24
    short_term_tasks: int = 6  # user study: tasks per (controller, type, seed)
    short_term_seeds: int = 4
    env_params: Optional[str] = None  # an EnvParams JSON; default: the shipped calibration if any, else defaults
    # the backend both studies run on: event | mjx; None: sim.backend (the calibration is the event backend's)
    backend: Optional[str] = None


def check(cfg) -> list[str]:
    """Problems of the ``calibrate`` / ``fidelity`` sections, each naming its key."""
    out = []
    c, f = cfg.get("calibrate"), cfg.get("fidelity")
    if c is not None:
        for k in ("n_samples", "n_rounds", "n_tasks", "n_seeds", "final_tasks", "final_seeds", "final_top", "max_steps",
                  "chunk"):
            if int(c[k]) < 1:
                out.append(f"calibrate.{k}={c[k]!r}: out of range (expected >= 1)")
        if not 0 < float(c.shrink) <= 1:
            out.append(f"calibrate.shrink={c.shrink!r}: out of range (expected in (0, 1])")
        for k in ("w_rank", "w_mu", "w_order"):
            if float(c[k]) < 0:
                out.append(f"calibrate.{k}={c[k]!r}: out of range (expected >= 0)")
        if c.start not in ("default", "calibrated") and not Path(str(c.start)).is_file():
            out.append(f"calibrate.start={c.start!r}: unknown (expected one of default, calibrated, or a "
                       "calibration file)")
        if not c.bounds:
            out.append("calibrate.bounds: empty (expected {path: [lo, hi]})")
        if c.get("ship", "choice") not in ("choice", "start"):
            out.append(f"calibrate.ship={c.ship!r}: unknown (expected one of choice, start)")
        for k in (c.get("humans") or {}):
            if k not in HUMAN_KEYS:
                out.append(f"calibrate.humans.{k}: unknown (expected one of {', '.join(HUMAN_KEYS)})")
    if f is not None:
        for k in ("sim_tasks", "sim_seeds", "max_steps", "short_term_tasks", "short_term_seeds"):
            if int(f[k]) < 1:
                out.append(f"fidelity.{k}={f[k]!r}: out of range (expected >= 1)")
        if f.get("backend") not in (None, "event", "mjx"):
            out.append(f"fidelity.backend={f.backend!r}: unknown (expected one of event, mjx, or null: sim.backend)")
    return out
