"""Stage ``export``: the artefact directory the online runtime loads.

The library's A-POMDP entries (models, alpha-vector policies with their bounds), the
ABPS models restricted to those entries (mu, sigma, observation log-probabilities, type
names) and the observation coding tables, with ``manifest.json`` holding the full
resolved config and every file's SHA-256 (``fabric_jax.artifacts``). The reactive
baseline is a simulator controller, not an alpha-vector policy: it is left out of the
export, and the manifest's ``abps.excluded`` says so.

Written into ``<run dir>/export`` (or ``export_dir``), atomically.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from pipelines import common, engine
from pipelines.app import entry

log = logging.getLogger("fabric_jax.pipeline")


def coding(obs_model: str, obs_code: str) -> dict:
    """Raw 9-bit observation vector -> the A-POMDP class and the ABPS code the models use."""
    from fabric_jax.artifacts.export import coding_tables
    from fabric_jax.models import observations as obsmod

    def to_code(v):
        return int(obsmod.encode(np.asarray(v, bool)))

    to_abps = (lambda v: int(obsmod.abps_code6(np.asarray(v, bool)))) if obs_code == "code6" else to_code
    return coding_tables(obsmod.OBSERVABLES, lambda v: int(obsmod.code_to_class(to_code(v), obs_model)), to_abps)


@engine.register("export", sections=("export_dir",), upstream=("library", "abps_models"))
def compute(ctx: engine.StageContext) -> dict:
    from fabric_jax.abps.store import load_abps_models, load_library
    from fabric_jax.artifacts.export import export_artifacts, load_artifacts
    from fabric_jax.sim import controllers as ctl
    from fabric_jax.struct import take

    cfg = ctx.cfg
    lib = load_library(ctx.inputs["library"] / "library.npz")
    m = load_abps_models(ctx.inputs["abps_models"] / "models.npz")
    keep = [i for i in range(lib.n_policies) if int(lib.kinds[i]) == ctl.APOMDP]
    if not keep:
        raise ValueError("export: the library has no A-POMDP entry (only reactive/none baselines)")
    entries = [(lib.names[i], take(lib.models, i), take(lib.policies, i)) for i in keep]
    abps = {"mu": m.mu[:, keep], "sigma": m.sigma[:, keep], "obs_log_probs": m.obs_log_probs[keep],
            "type_names": list(m.type_names), "policy_names": [lib.names[i] for i in keep],
            "obs_code": m.obs_code, "performance_kind": m.kind,
            "excluded": [lib.names[i] for i in range(lib.n_policies) if i not in keep]}
    target = Path(cfg.export_dir) if cfg.get("export_dir") else ctx.out / "artifacts"
    path = export_artifacts(target, library=entries, abps=abps, config=OmegaConf.to_container(cfg, resolve=True),
                            coding=coding(lib.obs_model, m.obs_code), overwrite=True)
    art = load_artifacts(path)
    if cfg.get("export_dir"):
        ctx.add_output(target)  # verified before reuse like the stage's own files
    final = target if cfg.get("export_dir") else ctx.run_dir / "export" / "artifacts"  # after the stage's rename
    log.info("export: %d policies, %d types -> %s", len(art.names), len(art.type_names), final)
    return {"path": str(final), "policies": len(art.names), "types": len(art.type_names),
            "excluded": abps["excluded"]}


main = entry(("export",))

if __name__ == "__main__":
    main()
