"""Simulation fidelity: the original's trained models as targets, the metrics against them, the calibration fit.

- ``reference``: the shipped targets (``reference_models()``: the simulation study's ``.mat`` models);
- ``metrics``: code-histogram TV distance, type separation, rankings, ``simulation_fidelity``;
- ``measure``: a (policy, type) grid rolled out and reduced to those quantities;
- ``short_term``: proactive / reactive / alone with paired tests and the user-study targets;
- ``calibration``: parameter spaces over pytrees, the fit loss, batched search and an optax surrogate.

``calibrated_env_params(base)`` reads the calibrated environment parameters shipped with the package
(``data/calibrated_env_params.json``, written by ``python -m pipelines.calibrate``).
"""

from __future__ import annotations

from importlib import resources

__all__ = ["CALIBRATED_FILE", "calibrated_env_params", "calibrated_file", "has_calibration"]

CALIBRATED_FILE = "calibrated_env_params.json"


def calibrated_file():
    """Path-like of the shipped calibration file (it may be absent in a development tree)."""
    return resources.files("fabric_jax.fidelity").joinpath("data", CALIBRATED_FILE)


def has_calibration() -> bool:
    return calibrated_file().is_file()


def calibrated_env_params(base=None):
    """The shipped calibrated ``EnvParams`` (fields absent from the file keep ``base``, default the defaults).

    Raises FileNotFoundError naming the file when the package has none.
    """
    from pathlib import Path

    from fabric_jax.sim.params import load_env_params

    f = calibrated_file()
    if not f.is_file():
        raise FileNotFoundError(f"{f}: no calibrated environment parameters shipped (run python -m pipelines.calibrate)")
    return load_env_params(Path(str(f)), base=base)
