"""``python -m pipelines.train`` (console script ``fabric-train``): every stage, end to end.

humans → library → abps_models → evaluate → export → report, each reused when its
config and inputs are unchanged (see ``pipelines.engine``).
"""

from pipelines.app import PIPELINE, entry

main = entry(PIPELINE)

if __name__ == "__main__":
    main()
