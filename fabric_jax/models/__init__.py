"""Models: POMDP/MDP pytrees and their validation, model files (POMDPX, Cassandra ``.pomdp``, JSON),
the built-in A-POMDPs and reactive MDP, observation coding, perturbation and generators.

The names below are imported on first use (``from fabric_jax.models import POMDP``), so importing
one submodule does not load the others.
"""

from fabric_jax.lazy import lazy_exports

_EXPORTS = {
    "POMDP": "pomdp", "SparsePOMDP": "pomdp", "sparsify": "pomdp", "MDP": "pomdp", "ModelError": "pomdp", "Problem": "pomdp", "validate": "pomdp",
    "check": "pomdp", "stack": "pomdp", "unstack": "pomdp", "expected_reward": "pomdp",
    "load_model": "io", "save_model": "io", "ModelFormatError": "io",
    "builtin_model": "library", "BUILTIN_MODELS": "library", "reactive_mdp": "library",
    "perturb_batch": "perturb", "perturb_rows": "perturb",
    "tag": "generators", "rock_sample": "generators", "random_sparse": "generators",
}
__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
