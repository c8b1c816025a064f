# python -m pipelines.calibrate: fit EnvParams so the simulation study (14 published policies x 10 published
# types) matches the original's trained models (fabric_jax/fidelity/data/sim_exp4_7000t.json) on the fit half
# of the (policy, type) cells; the other half is reported held out. calibrate.write_package=true also writes the
# result (its fitted fields) into the package's shipped calibration (fabric_jax/fidelity/data/calibrated_env_params.json)
# as the simulation study's own fields (settings.simulation_study); the file's shared fields, the user study's
# world, are kept. (One storage tray in the simulation study: the human's
# placement accuracy is not identifiable there and is not fitted.) The fit is for the simulation study's humans
# (fabric_jax.sim.study.simulation_human_config, recorded in the file's meta.humans): re-fit when they change. The
# start is always a candidate: of the search's final_top best settings and the start, re-measured at final_tasks x
# final_seeds, the one shipped meets the ranking targets (Spearman, reactive-best, base - random, type separation)
# where one does, with the lowest fit loss (meta.chosen; every candidate's figures in meta.final_candidates).
n_samples: 256
n_rounds: 3
shrink: 0.5
surrogate: true
n_tasks: 20
n_seeds: 2
final_tasks: 200  # 800 packages per cell: the benchmark's size (base - random moves by ~0.05 at 240)
final_seeds: 4
final_top: 6     # the search's best settings re-measured at the final size beside the start
max_steps: 24
chunk: 64
w_rank: 0.5
w_mu: 0.02
w_order: 2.0           # + w_order (max(0, random - base) / sd(mu_ref) + max(0, reactive-best types - 1) / 10)
skip_defective: true   # fit cells: the checkerboard's, less those whose reference holds defective tasks of the
                       # original's run (fabric_jax.fidelity.reference.reference_defects)
start: default   # default | calibrated (the shipped calibration) | a calibration file (the shipped format)
write_package: false
ship: choice     # choice (choose_final) | start (ship the start, re-measured beside the search's best)
bounds:
  event.wait_time: [5.0, 60.0]
  same_action_timeout: [1.0, 6.0]
  event.robot_grasp_median: [1.0, 8.0]
  robot_grasp_success: [0.5, 1.0]
  p_miss[0]: [0.0, 0.2]
  p_miss[1]: [0.0, 0.5]
  p_miss[2]: [0.0, 0.5]
  p_miss[3]: [0.0, 0.5]
  p_miss[4]: [0.0, 0.5]
  p_false[1]: [0.0, 0.2]
  p_false[3]: [0.0, 0.1]
  p_false[4]: [0.0, 0.3]
  robot_effect_prob[4]: [0.0, 1.0]   # graspPlanning prompts the human (to Evaluating)
  plan_answer[0]: [0.0, 1.0]         # a beginner answers graspPlanning by going on itself (else leaves it to the robot)
  event.hand_speed_lo: [0.15, 0.6]   # m/s at expertise 0
  event.hand_speed_hi: [0.4, 1.2]    # m/s at expertise 1
  event.log_median[0]: [0.0, 2.5]   # graspAttempt: log of the median duration (s) at the reference speed
  event.log_median[1]: [-0.5, 2.0]  # lookAround
  event.log_median[3]: [-0.5, 2.5]  # walkAway
# the humans fitted for: overrides of fabric_jax.sim.study.simulation_human_config (temperature, epsilon, horizon,
# leaf, belief_weight, sampler_min_without_taskrobot); {} = the study's own
humans: {}
