"""Hydra entry points: one per stage (``python -m pipelines.<stage>``) and ``pipelines.train`` for all."""

from __future__ import annotations

import importlib
import logging
from contextlib import contextmanager
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from pipelines import config as _config  # noqa: F401  (registers the schemas)
from pipelines import engine

log = logging.getLogger("fabric_jax.pipeline")

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")  # absolute: works for -m, scripts and tests

STAGE_MODULES = ("humans", "library", "abps_models", "evaluate", "fidelity", "export", "report", "fit", "calibrate")
PIPELINE = ("humans", "library", "abps_models", "evaluate", "fidelity", "export", "report")


def load_stages() -> None:
    for mod in STAGE_MODULES:
        try:
            importlib.import_module(f"pipelines.{mod}")
        except ModuleNotFoundError as e:  # a stage module not written yet
            if e.name != f"pipelines.{mod}":
                raise


def compilation_cache_dir() -> str:
    """``$FABRIC_JAX_CACHE`` (default ~/.cache/fabric_jax/jax; empty: no caches)."""
    import os

    return os.environ.get("FABRIC_JAX_CACHE", str(Path.home() / ".cache" / "fabric_jax" / "jax"))


def enable_compilation_cache() -> None:
    """Persist XLA compilations across runs (``compilation_cache_dir``): a rerun or a resumed run skips the
    compiles, which dominate small runs on a CPU. Every program is kept (none is too fast to compile): a warm
    run of the default pipeline otherwise compiled ~200 small ones again (eager operations among them)."""
    path = compilation_cache_dir()
    if not path:
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


@contextmanager
def traced_program_cache(enabled: bool):
    """``fabric_jax.jitcache`` on under ``compilation_cache_dir()/traced`` while the stages run (``jit_cache``
    config key; off with an empty ``$FABRIC_JAX_CACHE``), restored afterwards."""
    from fabric_jax import jitcache

    before = jitcache.directory()
    path = compilation_cache_dir()
    jitcache.configure(Path(path) / "traced" if enabled and path else None)
    try:
        yield
    finally:
        jitcache.configure(before)


def run_dir() -> Path:
    return Path(HydraConfig.get().runtime.output_dir)


def run_stages(cfg: DictConfig, targets: tuple[str, ...]) -> dict[str, str]:
    load_stages()
    rd = run_dir()
    keys: dict[str, str] = {}
    for t in targets:
        if t in engine.stages():
            engine.run_stage(t, cfg, rd, keys)
    return keys


def check_at_start(cfg: DictConfig) -> None:
    """Every config section, the experiment name and the input files checked before any stage runs."""
    _config.check_config(cfg, HydraConfig.get().runtime.choices.get("experiment"), CONF_DIR)


def entry(targets: tuple[str, ...]):
    """A Hydra main function that runs ``targets`` (and their upstream stages)."""

    @hydra.main(config_path=CONF_DIR, config_name="config", version_base="1.3")
    def _main(cfg: DictConfig) -> None:
        logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)  # no "no TPU" noise on CPUs
        with engine.user_errors():  # bad config or input: its message and exit 2, no traceback
            check_at_start(cfg)
            enable_compilation_cache()
            from fabric_jax.scale.distributed import init_distributed

            init_distributed(cfg.distributed)  # no-op for one process; before any other JAX work
            with traced_program_cache(bool(cfg.get("jit_cache", True))):
                keys = run_stages(cfg, targets)
        rd = run_dir()
        from pipelines.summary import print_summary

        print_summary(rd, list(keys))

    return _main
