# Task 3 of the paper: wipe the bowl with a sponge back and forth for N in {1, 2, 3} rounds, then release it.
name: wipe
num_demos: 200

env:  # kwargs of fmvla.tasks.wipe.WipeEnv
  control_freq: 20
  horizon_s: 60.0
  wrench_freq: 100
  wrench_noise:
    force_white_std: 0.15
    torque_white_std: 0.004
    force_bias_std: 0.6
    torque_bias_std: 0.015
    bias_tau_s: 30.0
  cameras: [head, right_wrist, left_wrist]
  camera_height: 64
  camera_width: 64
  render_geoms: collision
  still_duration_s: 3.0
  still_radius: 0.004  # m: both hands stay this close to where the still window began (a stopped robot, not a slow one)
  gravity_compensation: true  # tare the hand's weight below the wrist sensor, as real F/T drivers do (env.wrench_history(tool_weight=True): uncompensated)
  force_limit: 70.0  # N of contact force on either wrist, held for force_limit_window_s: protective stop (failure "force_limit"); null: off
  force_limit_window_s: 0.15
  end_on_failure: true
  init_joint_noise: 0.02
  targets: [1, 2, 3]
  bowl_x_range: [0.0, 0.06]
  bowl_y_range: [-0.14, -0.08]
  sponge_x_range: [-0.13, -0.07]
  sponge_y_range: [-0.36, -0.30]
  rim_zone: 0.045  # m from the bowl centre along the wipe axis: a stroke runs from one rim zone to the other
  contact_gap_s: 0.15  # s of lost sponge-bowl contact that voids the current stroke

expert:  # fmvla.tasks.wipe_expert.WipeExpertConfig
  start_delay_s: [0.2, 3.0]
  dwell_s: [0.3, 2.5]
  stroke_speed: [0.05, 0.10]
  stroke_reach: [0.06, 0.07]
  press: [0.006, 0.012]
  grasp_height: [0.016, 0.016]  # m of the grip site above the sponge centre when the gripper closes (top face: +0.022)
  transit_speed: 0.25
  action_noise: {std: 0.0, corr_s: 0.5, duty: 1.0, burst_s: 1.0, phases: null}  # DART: perturb the executed position commands (action units) in these expert phases (null: all), record the clean ones (fmvla.tasks.demo_noise)

eval:
  trials: {1: 6, 2: 6, 3: 6}
  seed_start: 1000000
