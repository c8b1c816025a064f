"""fabric_jax: A-POMDP short-term and ABPS long-term adaptation for collaborative robots, in JAX.

Importing the package is cheap: subpackages are imported on use, and MJX is only
imported by ``fabric_jax.sim`` when a physics scene is built.

The base every package may import: ``vocab`` (names and indices, stdlib only), ``online`` and
``online_search`` (the online formulas and the lookahead search over numpy or jax.numpy, numpy
only) and ``struct`` (the pytree dataclass convention; imports jax, so not the runtime's).
"""

import importlib

__version__ = "0.1.0"

_BASE = ("vocab", "online", "online_search", "struct")
__all__ = ["__version__", *_BASE]


def __getattr__(name):
    if name in _BASE:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
