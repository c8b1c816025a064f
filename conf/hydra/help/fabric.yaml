# fabric_jax's --help (Hydra app help): description, stages, main keys, then the config groups.
app_name: fabric-train
header: |
  ${hydra.help.app_name} (fabric_jax): train, evaluate and deploy FABRIC (A-POMDP + Adaptive Bayesian
  Policy Selection) for a collaborative robot, end to end, into the run directory outputs/<run_name>/.

  Usage: fabric-train [key=value ...] [group=option ...] [-m key=a,b ...]
         python -m pipelines.<stage> [...]    (one stage and what it needs)
         fabric-train --version              (fabric_jax's version)

footer: |
  Examples:
    fabric-train experiment=tiny              seconds-scale smoke run (outputs/tiny)
    fabric-train experiment=paper             the paper's scale, MJX backend (GPU)
    fabric-train -m library.k=4,8 seed=0,1    a sweep, collected into multirun/<run_name>/sweep.parquet
    fabric-train library.k=12 --cfg job       print the composed config and exit
  A finished stage is reused when its config and inputs are unchanged; an interrupted run resumes.
  Hydra's own flags: --hydra-help.

template: |
  ${hydra.help.header}
  == Stages (in order) ==
    humans       types.parquet, behaviour.parquet, likelihood.parquet   (human types and their validation)
    library      library.npz, report.parquet                            (perturbed A-POMDPs, solved and pruned)
    abps_models  models.npz, tasks.parquet, performance.parquet, steps.parquet, rollouts.mcap
    evaluate     evaluation.parquet, short_term.parquet, regret.parquet (ABPS against the baselines)
    fidelity     fidelity.parquet, fidelity.json, short_term.parquet    (ours vs the original; issue-14 targets met or not)
    export       artifacts/ (manifest.json + .npz) for fabric-runtime
    report       PNG figures and report.html
    fit          (python -m pipelines.fit) an A-POMDP and human types learned from logged steps

  == Main keys ==
    seed=0                    PRNG seed of the whole run
    run_name=default          the run directory outputs/<run_name>
    model=user_study          base A-POMDP (user_study | simulation); model.path=FILE.pomdpx for your own
    sim=event                 simulator backend (event | mjx)
    library.n_candidates=64   perturbed candidate policies; library.k=8 policies kept
    humans.n_unknown=16       unknown (sampled) human types beside the 16 known ones
    abps.n_tasks=30           training tasks per (policy, type) pair
    scenario.n_tasks=24       evaluation tasks; scenario.switch_every=6; scenario.n_seeds=4
    solver.n_beliefs=64       belief points of the point-based solver; solver.max_iter=200
    experiment=tiny|paper     a preset of the keys above

  == Configuration groups ==
  Compose your configuration from those groups (group=option)

  $APP_CONFIG_GROUPS

  == Config ==
  Override anything in the config (foo.bar=value)

  $CONFIG

  ${hydra.help.footer}
