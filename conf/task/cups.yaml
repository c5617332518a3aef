# Task 1 of the paper: find the block under one of two cups (front or back), pick it up with the left hand.
name: cups
num_demos: 200

env:  # kwargs of fmvla.tasks.cups.CupsEnv (everything needed to rebuild the env is stored per demo)
  control_freq: 20  # Hz; each control step must hold a whole number of 100 Hz wrench samples (20 or 25)
  horizon_s: 75.0  # time limit of an episode (the expert needs ~25 s for the front cup, ~40 s for the back)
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
  still_duration_s: 3.0  # the episode ends once the right gripper is open and both arms still this long
  still_radius: 0.004  # m: both hands stay this close to where the still window began (a stopped robot, not a slow one)
  gravity_compensation: true  # tare the hand's weight below the wrist sensor, as real F/T drivers do (env.wrench_history(tool_weight=True): uncompensated)
  force_limit: 70.0  # N of contact force on either wrist, held for force_limit_window_s: protective stop (failure "force_limit"); null: off
  force_limit_window_s: 0.15
  end_on_failure: true  # stop an episode as soon as it cannot succeed any more (re-inspection, a drop)
  init_joint_noise: 0.02  # rad, std of the initial joint perturbation
  front_x_range: [-0.18, -0.13]  # m, the front cup's centre (robots at -x); the left arm reaches x <= ~0
  spacing_range: [0.12, 0.15]  # m from the front cup's centre to the back cup's, along +x
  cup_y_range: [-0.12, -0.03]  # m, each cup: the right arm carries cups aside to -y, the left reaches in
  block_offset: 0.004  # m, largest offset of the block from the centre of its cup
  lift_height: 0.03  # m of the rim above the table that counts as a lift (re-armed once it rests again)
  grasp_height: 0.02  # m the block must be above the table in the left hand to count as grasped
  knob_length: 0.024  # m along y, across the right fingers' closing axis (width 2.4 cm): how far off in y a grasp may close
  observe_uncovered_block: true  # object_state shows the block once no cup covers it (as the cameras do); false: never (before 2026-12-17)

expert:  # fmvla.tasks.cups_expert.CupsExpertConfig: ranges are drawn per episode (dwells per dwell)
  start_delay_s: [0.2, 3.0]  # wide, so elapsed time at the hover does not tell which cup comes next
  hover_height: [0.05, 0.09]
  hover_dwell_s: [0.3, 2.0]
  pause_back_s: [0.1, 0.5]
  transit_speed: [0.14, 0.2]
  carry_speed: [0.1, 0.14]
  approach_speed: [0.04, 0.07]
  lift_clearance: [0.09, 0.12]
  aside_dy: [0.2, 0.24]
  block_lift: [0.08, 0.12]
  left_retreat_dy: [0.2, 0.24]
  grip_settle_s: [0.2, 0.4]
  action_noise: {std: 0.0, corr_s: 0.5, duty: 1.0, burst_s: 1.0, phases: null}  # DART: perturb the executed position commands (action units) in these expert phases (null: all), record the clean ones (fmvla.tasks.demo_noise)

eval:  # the paper's protocol: 9 trials per target (0 = front cup, 1 = back cup), seeds disjoint from demos
  trials: {0: 9, 1: 9}
  seed_start: 1000000
