"""Simulation fidelity: the original's trained models as targets, the metrics against them, the calibration fit.

- ``reference``: the shipped targets (``reference_models()``: the simulation study's ``.mat`` models);
- ``metrics``: code-histogram TV distance, type separation, rankings, ``simulation_fidelity``;
- ``measure``: a (policy, type) grid rolled out and reduced to those quantities;
- ``short_term``: proactive / reactive / alone with paired tests and the user-study targets;
- ``calibration``: parameter spaces over pytrees, the fit loss, batched search and an optax surrogate.
- ``human_actions``: the original's logged human actions per cell and a human action model's likelihood on them.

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


def calibrated_env_params(base=None, setting: str | None = None, path=None):
    """The shipped calibrated ``EnvParams``: the file's shared fields on top of ``base`` (default the defaults),
    then, for ``setting`` ("simulation_study" | "user_study"), that setting's own fitted fields (the simulation
    study's belt wait and decision timeout belong to its setup, not to the user study's).

    path: read this calibration file (the shipped file's format, e.g. a ``pipelines.calibrate`` run's) instead of
    the package's. Raises FileNotFoundError naming the file when there is none.
    """
    import json
    from pathlib import Path

    from fabric_jax.sim.params import env_params_from_dict, load_env_params

    f = calibrated_file() if path is None else Path(path)
    if not f.is_file():
        raise FileNotFoundError(f"{f}: no calibrated environment parameters shipped (run python -m pipelines.calibrate)")
    p = load_env_params(Path(str(f)), base=base)
    own = json.loads(f.read_text()).get("settings", {}).get(setting) if setting else None
    if own:
        p = env_params_from_dict(own, base=p, source=f"{f}: settings.{setting}")
    return p
