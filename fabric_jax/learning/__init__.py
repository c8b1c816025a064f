"""Learning models from logged interactions: supervised counts, unsupervised maximum likelihood, type fitting.

The names below are imported on first use (``from fabric_jax.learning import fit_em``), so importing
one submodule does not load the others.
"""

import importlib

_EXPORTS = {
    "Sequences": "sequences", "make_sequences": "sequences", "concat_sequences": "sequences",
    "load_sequences": "data", "sequences_from_table": "data", "read_table": "data",
    "fit_supervised": "supervised", "SupervisedFit": "supervised",
    "fit_em": "unsupervised", "fit_gradient": "unsupervised", "UnsupervisedFit": "unsupervised",
    "fit_type": "types", "TypeFit": "types",
    "table_from_mcap": "mcap_input",
    "sample_sequences": "synthetic",
}
__all__ = list(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
