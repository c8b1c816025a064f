"""Analyses of a pipeline run: loading its tables, and the figures of the report and notebooks.

``load_run(run_dir)`` -> ``RunTables`` (``fabric_jax.analysis.rundir``); figure functions in
``fabric_jax.analysis.figures`` (matplotlib is imported only when a figure is made).
"""

from fabric_jax.analysis.rundir import TABLES, RunDirError, RunTables, load_run, load_table

__all__ = ["TABLES", "RunDirError", "RunTables", "load_run", "load_table", "figures"]


def __getattr__(name):
    if name == "figures":
        import importlib

        return importlib.import_module("fabric_jax.analysis.figures")
    raise AttributeError(f"module 'fabric_jax.analysis' has no attribute {name!r}")
