"""ABPS, long-term adaptation: the policy library, the performance and observation models, the
type belief, policy selection, training, evaluation and regret, and their stored artefacts.

The names below are imported on first use (``from fabric_jax.abps import Library``), so importing
one submodule does not load the others (``evaluate`` pulls in the simulator).
"""

from fabric_jax.lazy import lazy_exports

_EXPORTS = {
    "Library": "library", "generate_library": "library", "check_library": "library",
    "PerformanceModel": "performance", "fit_performance": "performance", "gaussian_model": "performance",
    "ObservationModel": "observation_model", "fit_observation_model": "observation_model",
    "SelectionConfig": "selection", "policy_scores": "selection", "select_policy": "selection",
    "type_belief_update": "type_belief", "uniform_log_belief": "type_belief",
    "train_abps": "training",
    "EvalScenario": "evaluate",
    "oracle_policy": "regret", "regret_from_rollouts": "regret",
    "ABPSModels": "store", "save_library": "store", "load_library": "store",
    "save_abps_models": "store", "load_abps_models": "store",
}
__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
