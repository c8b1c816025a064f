"""``python -m pipelines.train`` (console script ``fabric-train``): every stage, end to end.

humans → library → abps_models → evaluate → export → report, each reused when its
config and inputs are unchanged (see ``pipelines.engine``). ``--help`` describes the stages
and main keys (``conf/hydra/help/fabric.yaml``); ``--version`` prints fabric_jax's version.
"""

import sys

from pipelines.app import PIPELINE, entry

_hydra_main = entry(PIPELINE)


def main() -> None:
    """Console entry: ``--version`` answers fabric_jax's version (Hydra's would be its own); else Hydra."""
    if "--version" in sys.argv[1:]:
        from fabric_jax import __version__

        print(f"fabric-train (fabric_jax) {__version__}")
        return
    _hydra_main()


if __name__ == "__main__":
    main()
