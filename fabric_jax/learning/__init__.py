"""Learning models from logged interactions: supervised counts, unsupervised maximum likelihood, type fitting.

The names below are imported on first use (``from fabric_jax.learning import fit_em``), so importing
one submodule does not load the others.
"""

from fabric_jax.lazy import lazy_exports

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


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
