# @package _global_
# The FABRIC simulation study: the 11-state simulation A-POMDP, the published library of 14 policies
# (base, policy1..12, reactive) and the 10 published human types (shipped with the package, GPL-3.0:
# fabric_jax/models/data/sim_library, fabric_jax/humans/data/sim_types), one package per task (success when
# either partner inspects and stores it, fail when the belt runs it into the uninspected container).
# The abps_models stage trains on the 10 POMDPX types; later stages see their traits (from the names).
defaults:
  - override /model: simulation
# The humans: fabric_jax.sim.study.simulation_human_config() (tests/test_study_settings.py holds these equal to
# its SIM_HUMAN_* constants): the original simulator's sampler (pipelines.common.human_config gives the simulation
# study MC_SAMPLER_RULES, its world tables as the original read them and its sensing rules R1-R3, Rules.sense_*),
# humans acting on the original's logged actions per state (counted on the fit half of the cells, without the
# reference's defective ones: sim.study.logged_action_counts), an 8-step lookahead's softmax at temperature 2.0
# from the random policy's value (no uniform noise) their Dirichlet prior of weight 2 (sim.study.SIM_LOGGED_HUMANS;
# action_prior: null and belief_weight 0.3, temperature 1.1 are the belief humans, SIM_BELIEF_HUMANS), and no
# fatigue or annoyance across tasks (the original trained its models with useTransitionFunction off).
humans:
  temperature: 2.0
  epsilon: 0.0
  horizon: 8
  leaf: random
  belief_weight: 0.0
  action_prior: 2.0
  responsive: false
sim:
  setting: simulation_study
  max_steps_per_task: 24
library:
  # the original simulator's reactive robot (sim.study.SIM_REACTIVE): its observation agent's state map, 15 s
  reactive_rules: observation_agent
  reactive_time_limit: 15.0
  policy_files:
    - ${fabric_data:models/data/sim_library/base.pomdpx}
    - ${fabric_data:models/data/sim_library/policy1.pomdpx}
    - ${fabric_data:models/data/sim_library/policy2.pomdpx}
    - ${fabric_data:models/data/sim_library/policy3.pomdpx}
    - ${fabric_data:models/data/sim_library/policy4.pomdpx}
    - ${fabric_data:models/data/sim_library/policy5.pomdpx}
    - ${fabric_data:models/data/sim_library/policy6.pomdpx}
    - ${fabric_data:models/data/sim_library/policy7.pomdpx}
    - ${fabric_data:models/data/sim_library/policy8.pomdpx}
    - ${fabric_data:models/data/sim_library/policy9.pomdpx}
    - ${fabric_data:models/data/sim_library/policy10.pomdpx}
    - ${fabric_data:models/data/sim_library/policy11.pomdpx}
    - ${fabric_data:models/data/sim_library/policy12.pomdpx}
    - ${fabric_data:models/data/sim_library/reactive.pomdpx}
run_name: simulation_study
