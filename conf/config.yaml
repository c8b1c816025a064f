# fabric_jax default run: end to end on a laptop CPU in a few minutes.
defaults:
  - base_config
  - model: user_study
  - humans: default
  - solver: default
  - library: default
  - sim: event
  - abps: default
  - scenario: switching
  - fit: default
  - calibrate: default
  - fidelity: default
  - _self_
  - optional experiment: null
  - override hydra/help: fabric   # fabric-train --help (conf/hydra/help/fabric.yaml)

seed: 0
run_name: default
jit_cache: true   # traced programs cached on disk beside the compile cache ($FABRIC_JAX_CACHE/traced)

hydra:
  run:
    dir: outputs/${run_name}
  sweep:
    dir: multirun/${run_name}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  callbacks:
    collect:
      _target_: pipelines.collect.CollectSweep
