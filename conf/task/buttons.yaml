# Task 2 of the paper: press the blue button N in {1, 2, 3} times, then open the gripper.
name: buttons
num_demos: 350

env:  # kwargs of fmvla.tasks.buttons.ButtonsEnv (everything needed to rebuild the env is stored per demo)
  control_freq: 20  # Hz; each control step must hold a whole number of 100 Hz wrench samples (20 or 25)
  horizon_s: 45.0  # time limit of an episode
  wrench_freq: 100  # Hz, sampled inside the 2 ms physics substeps
  wrench_noise:  # F/T sensor model: white noise + slowly drifting bias (Ornstein-Uhlenbeck)
    force_white_std: 0.15  # N
    torque_white_std: 0.004  # N m
    force_bias_std: 0.6  # N
    torque_bias_std: 0.015  # N m
    bias_tau_s: 30.0  # s
  cameras: [head, right_wrist, left_wrist]
  camera_height: 64
  camera_width: 64
  render_geoms: collision  # collision geoms painted like the visuals: ~5x faster than visual meshes on CPU
  still_duration_s: 3.0  # success needs the gripper open and the arms still this long (paper: ~3 s)
  still_radius: 0.004  # m: both hands stay this close to where the still window began (a stopped robot, not a slow one)
  gravity_compensation: true  # tare the hand's weight below the wrist sensor, as real F/T drivers do (env.wrench_history(tool_weight=True): uncompensated)
  force_limit: 70.0  # N of contact force on either wrist, held for force_limit_window_s: protective stop (failure "force_limit"); null: off
  force_limit_window_s: 0.15
  end_on_failure: true  # stop an episode as soon as it cannot succeed any more (e.g. overcount)
  init_joint_noise: 0.02  # rad, std of the initial joint perturbation
  targets: [1, 2, 3]
  button_x_range: [-0.05, 0.08]  # m, table frame
  button_y_range: [-0.32, -0.18]  # m, in front of the right arm
  click_depth: 0.009  # m of cap travel that clicks
  rearm_depth: 0.004  # m: the cap must rise above this before it can click again

expert:  # fmvla.tasks.buttons_expert.ButtonsExpertConfig: ranges are drawn per episode or per press
  start_delay_s: [0.2, 4.0]  # wide, so elapsed time at the hover does not tell the press count
  hover_height: [0.008, 0.011]  # m, grip site above the cap (fingertips 2.5-5.5 mm above it): a press moves the hand ~1.5-2 cm, so the count is in the wrench, not the joints
  hover_dwell_s: [0.3, 3.0]
  descent_speed: [0.05, 0.12]
  extra_depth: [0.002, 0.005]
  hold_s: [0.05, 0.3]
  push_ramp: [0.002, 0.004]
  transit_speed: 0.25
  tap_share: 0.0  # chance per press of a tap short of the click first, then the press: contacts that did not count
  tap_depth: [0.0015, 0.003]  # m of cap travel of such a tap
  tap_descent_speed: [0.04, 0.06]  # m/s, slow: a fast descent overshoots by a few mm
  action_noise: {std: 0.0, corr_s: 0.5, duty: 1.0, burst_s: 1.0, phases: null}  # DART: perturb the executed position commands (action units) in these expert phases (null: all), record the clean ones (fmvla.tasks.demo_noise)

eval:  # the paper's protocol: 6 trials per N, seeds disjoint from every demo seed
  trials: {1: 6, 2: 6, 3: 6}
  seed_start: 1000000
