"""The bimanual base environment every fmvla task builds on.

Two 7-DoF Panda arms side by side ("parallel": robot0 is the RIGHT arm, robot1 the LEFT arm) with
OSC_POSE controllers, like the paper's AgiBot G1 upper body. Per control step it gives:
- RGB from a head camera and both wrist cameras (rendering switchable off: the fast path),
- joint state d_s = 16: [right arm 7 joints, left arm 7 joints, right gripper opening, left gripper
  opening] (openings in [0, 1], 1 = fully open),
- end-effector poses, the task's visible-object state and the instruction string,
- the 6-axis wrench of BOTH wrists sampled at exactly `wrench_freq` Hz inside the physics substeps,
  noisy as a real sensor (fmvla.tasks.wrench), the clean stream kept for tests.
Ground-truth task events are tracked at every physics substep by the task subclass and exposed per
step in `info`, and as success + failure reason at episode end.

Actions (14-d, each in [-1, 1]): [right dpos(3), right drot(3), right gripper, left dpos(3),
left drot(3), left gripper]; OSC scales deltas to 5 cm and 0.5 rad per step; gripper -1 open, +1 close.
"""

from __future__ import annotations

import copy
from collections import OrderedDict

import numpy as np
import robosuite.utils.transform_utils as T
from robosuite.controllers import load_composite_controller_config
from robosuite.environments.manipulation.two_arm_env import TwoArmEnv
from robosuite.models.arenas import TableArena
from robosuite.models.tasks import ManipulationTask

from fmvla.shapes import ARMS
from fmvla.tasks.rendering import (
    disable_expensive_flags,
    fast_render_xml,
    look_at_quat,
    paint_collision_geoms_like_visuals,
)
from fmvla.tasks.wrench import WrenchNoise, WrenchRecorder

CAMERAS = {"head": "head", "right_wrist": "robot0_eye_in_hand", "left_wrist": "robot1_eye_in_hand"}
PANDA_FINGER_SPAN = 0.08  # m between fingers when fully open (two 0.04 m finger joints)
TABLE_TOP_Z = 0.8


class BimanualWrenchEnv(TwoArmEnv):
    """Base class: subclasses add objects, layout randomisation, event detection and the outcome."""

    task_name = "base"
    table_full_size = (0.9, 1.2, 0.05)
    # The head camera looks at the right-hand work area where all three tasks happen; a task may re-aim it.
    head_look_at = (0.02, -0.08, 0.8)
    head_fovy = 60.0

    def __init__(
        self,
        *,
        control_freq: float = 20.0,
        horizon_s: float = 30.0,
        wrench_freq: float = 100.0,
        wrench_noise: dict | None = None,
        render: bool = False,
        cameras: tuple[str, ...] | list[str] = ("head", "right_wrist", "left_wrist"),
        camera_height: int = 64,
        camera_width: int = 64,
        render_geoms: str = "visual",
        still_duration_s: float = 3.0,
        still_radius: float = 0.004,
        gripper_open_threshold: float = 0.8,
        end_on_failure: bool = True,
        init_joint_noise: float = 0.02,
        osc_kp: float = 150.0,
        gravity_compensation: bool = True,
        force_limit: float | None = 70.0,
        force_limit_window_s: float = 0.15,
        **task_kwargs,
    ):
        if task_kwargs:
            hint = ("; 'still_speed' became 'still_radius' when the task rules were tightened (2026-12-16): data "
                    "and checkpoints made before then were recorded under the old rules") if "still_speed" in task_kwargs else ""
            raise TypeError(f"{type(self).__name__}: unknown env options {sorted(task_kwargs)}{hint}")
        substeps = 1.0 / (control_freq * 0.002)
        per_sample = 1.0 / (wrench_freq * 0.002)
        if abs(substeps - round(substeps)) > 1e-9 or abs(per_sample - round(per_sample)) > 1e-9:
            raise ValueError(
                f"control_freq={control_freq} / wrench_freq={wrench_freq}: both periods must be whole numbers "
                "of the 2 ms physics step"
            )
        if round(substeps) % round(per_sample):
            raise ValueError(
                f"control_freq={control_freq}: each control step must hold a whole number of wrench samples at "
                f"{wrench_freq} Hz (e.g. 20 or 25 Hz with 100 Hz wrench)"
            )
        unknown_cams = set(cameras) - set(CAMERAS)
        if unknown_cams:
            raise ValueError(f"cameras: unknown {sorted(unknown_cams)}; valid: {sorted(CAMERAS)}")
        if render_geoms not in ("visual", "collision"):
            raise ValueError(f"render_geoms must be 'visual' or 'collision', got {render_geoms!r}")
        if not still_radius > 0:
            raise ValueError(f"still_radius must be > 0 m, got {still_radius}")
        if force_limit is not None and not force_limit > 0:
            raise ValueError(f"force_limit must be > 0 N or null (off), got {force_limit}")
        if not force_limit_window_s > 0:
            raise ValueError(f"force_limit_window_s must be > 0 s, got {force_limit_window_s}")

        self.wrench_freq = float(wrench_freq)
        self.horizon_s = float(horizon_s)
        self.render_enabled = bool(render)
        self.render_geoms = render_geoms
        self.camera_keys = tuple(cameras) if render else ()
        self.camera_height, self.camera_width = int(camera_height), int(camera_width)
        self.still_duration_s = float(still_duration_s)
        self.still_radius = float(still_radius)
        self.gravity_compensation = bool(gravity_compensation)
        self.force_limit = None if force_limit is None else float(force_limit)
        self._force_window = max(1, int(round(force_limit_window_s * wrench_freq)))
        self.gripper_open_threshold = float(gripper_open_threshold)
        self.end_on_failure = bool(end_on_failure)
        self._substeps_per_sample = int(round(per_sample))
        self._noise = WrenchNoise.from_dict(wrench_noise)
        horizon = int(round(horizon_s * control_freq))
        self._wrench = WrenchRecorder(horizon * int(round(substeps)) // self._substeps_per_sample + 1, wrench_freq, self._noise)
        self._episode_seed: int | None = None
        self._noise_rng = np.random.default_rng(0)
        init_rng = np.random.default_rng(0)  # robosuite resets once inside __init__: give it a valid episode
        self.target = self._sample_target(init_rng)
        self.layout = self._sample_layout(init_rng)

        controller = load_composite_controller_config(controller="BASIC", robot="Panda")
        controller["body_parts"] = {k: v for k, v in controller["body_parts"].items() if k in ("right", "left")}
        for part in controller["body_parts"].values():
            part["kp"] = float(osc_kp)

        super().__init__(
            robots=["Panda", "Panda"],
            env_configuration="parallel",
            controller_configs=controller,
            initialization_noise={"magnitude": float(init_joint_noise), "type": "gaussian"},  # drawn from self.rng
            use_camera_obs=False,  # we render ourselves, only the cameras asked for
            has_renderer=False,
            has_offscreen_renderer=self.render_enabled,
            render_collision_mesh=render_geoms == "collision",
            render_visual_mesh=render_geoms == "visual",
            control_freq=control_freq,
            lite_physics=True,
            horizon=horizon,
            ignore_done=False,
            hard_reset=False,  # layouts are applied to the live model, so no rebuild is needed
        )

    # ----------------------------------------------------------------- subclass hooks
    def _load_task_objects(self, arena) -> list:
        """Return the MujocoObjects of the task (added to the scene)."""
        return []

    def _setup_task_references(self) -> None:
        pass

    targets: tuple[int, ...] = (0,)  # the instruction targets this task can be given (subclasses set it)

    def target_for_seed(self, seed: int) -> int:
        """Targets cycle with the seed, so consecutive seeds give a balanced dataset (1, 2, 3, 1, ...)."""
        return int(self.targets[int(seed) % len(self.targets)])

    def _sample_target(self, rng: np.random.Generator) -> int:
        return int(rng.choice(self.targets))

    def _sample_layout(self, rng: np.random.Generator) -> dict:
        return {}

    def _apply_layout(self, layout: dict) -> None:
        pass

    def _reset_task(self) -> None:
        """Clear event trackers (called after the layout is applied and the sim is forwarded)."""

    def _task_substep(self) -> None:
        """Update event trackers; called after every 2 ms physics substep."""

    def visible_object_state(self) -> np.ndarray:
        return np.zeros(0)

    def task_event_counts(self) -> dict[str, int]:
        return {}

    def failure_detail(self) -> str | None:
        """How far a failed episode got, where the event counts and the reason do not say it (what fell,
        whether the tool was ever picked up); written to the trial record. None: nothing to add."""
        return None

    def trial_counts(self) -> dict[str, int]:
        """Counts of what a trial did besides its events, for its record in success and failure alike (buttons:
        presses that stopped short of the click). {}: nothing to add."""
        return {}

    @property
    def longest_still_s(self) -> float:
        """The longest stretch so far (s) that counted towards the still rule (`_update_stillness`): how near
        a timed-out policy came to the ending, `still_duration_s`."""
        return self._longest_still_steps / self.control_freq

    def event_times(self) -> dict[str, list[float]]:
        """Episode time (s) of every ground-truth event so far, by event name."""
        return {}

    def _task_step(self) -> None:
        """Per control step bookkeeping that needs more than the substep hook (e.g. grasp checks)."""

    def _task_started(self) -> bool:
        """Whether the robot has begun the task, so that stillness now means 'finished'."""
        return True

    def _task_outcome(self, settled: bool) -> tuple[bool, bool, str | None]:
        """(episode over, success, failure reason) from the ground-truth events."""
        return settled, settled, None

    @property
    def instruction(self) -> str:
        return ""

    # ----------------------------------------------------------------- model
    def _load_model(self):
        super()._load_model()
        for robot, offset in zip(self.robots, (-0.25, 0.25)):
            xpos = np.array(robot.robot_model.base_xpos_offset["table"](self.table_full_size[0])) + (0, offset, 0)
            robot.robot_model.set_base_xpos(xpos)
        arena = TableArena(
            table_full_size=self.table_full_size,
            table_friction=(1.0, 5e-3, 1e-4),
            table_offset=(0, 0, TABLE_TOP_Z),
        )
        arena.set_origin([0, 0, 0])
        base_x = self.robots[0].robot_model.base_xpos_offset["table"](self.table_full_size[0])[0]
        head_pos = (base_x + 0.2, 0.0, 1.75)  # high between the shoulders, looking down like a humanoid head
        arena.set_camera("head", pos=head_pos, quat=look_at_quat(head_pos, self.head_look_at),
                         camera_attribs={"fovy": str(self.head_fovy)})
        self.task_objects = self._load_task_objects(arena)
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[robot.robot_model for robot in self.robots],
            mujoco_objects=self.task_objects,
        )

    def edit_model_xml(self, xml_str):
        xml_str = super().edit_model_xml(xml_str)
        return fast_render_xml(xml_str, self.camera_width, self.camera_height)

    def _setup_references(self):
        super()._setup_references()
        model = self.sim.model
        self._sensor_slices = {}
        self._sensor_site = {}
        for arm, robot in zip(ARMS, self.robots):
            gripper = robot.gripper["right"]  # each Panda's single arm is called "right" by robosuite
            slices = []
            for kind in ("force_ee", "torque_ee"):
                sid = model.sensor_name2id(gripper.important_sensors[kind])
                adr = int(model.sensor_adr[sid])
                slices.append(slice(adr, adr + 3))
            self._sensor_slices[arm] = slices
            site = int(model.sensor_objid[model.sensor_name2id(gripper.important_sensors["force_ee"])])
            self._sensor_site[arm] = (site, int(model.site_bodyid[site]))
        self._eef_site = {arm: robot.eef_site_id["right"] for arm, robot in zip(ARMS, self.robots)}
        self._arm_qpos = [robot._ref_joint_pos_indexes for robot in self.robots]
        self._finger_qpos = [robot._ref_gripper_joint_pos_indexes["right"] for robot in self.robots]
        self._setup_task_references()

    def _setup_observables(self):
        # Observations are assembled directly in _get_observations: robosuite's per-substep observable
        # machinery would cost time for values we do not use.
        return OrderedDict()

    # ----------------------------------------------------------------- reset / step
    def reset(self, seed: int | None = None, target: int | None = None, layout: dict | None = None):
        """Start an episode. The seed fixes the initial arm pose, the target, the layout and the sensor
        noise; `target`/`layout` override what the seed would draw (used to rebuild a stored episode)."""
        self._episode_seed = seed
        self.rng = np.random.default_rng(seed)
        if target is not None:
            self.target = int(target)
        else:
            self.target = self.target_for_seed(seed) if seed is not None else self._sample_target(self.rng)
        # The layout is drawn even when a stored one replaces it, so the draws after it (the initial joint
        # noise, the sensor noise) are the same as in the episode being rebuilt.
        drawn = self._sample_layout(self.rng)
        self.layout = copy.deepcopy(layout) if layout is not None else drawn
        self._noise_rng = np.random.default_rng(self.rng.integers(2**63))
        return super().reset()

    def _reset_internal(self):
        super()._reset_internal()
        if self.render_enabled:
            disable_expensive_flags(self.sim._render_context_offscreen)
            if self.render_geoms == "collision":
                paint_collision_geoms_like_visuals(self.sim.model._model)
        self._apply_layout(self.layout)
        self.sim.forward()
        self._substep = 0
        self._still_steps = 0
        self._longest_still_steps = 0
        self._still_anchor = self._hand_positions()
        self.peak_force = {arm: 0.0 for arm in ARMS}  # N, the largest force held over the limit's window
        self._last_obs_sample = -1
        self.outcome = None  # (success, reason) once the episode is over
        self._reset_task()
        self._wrench.reset(self._noise_rng)
        self._record_wrench()

    def _update_observables(self, force=False):
        # robosuite calls this after every physics substep of step(): our substep hook.
        if force:
            return
        self._substep += 1
        if self._substep % self._substeps_per_sample == 0:
            # step2 leaves sensors describing the state BEFORE its integration; a forward pass makes sample
            # k describe exactly t = k / wrench_freq (and the last sample of a step the obs instant).
            self.sim.forward()
            self._record_wrench()
        self._task_substep()

    def _record_wrench(self):
        data = self.sim.data.sensordata
        readings = {arm: np.concatenate([data[f], data[t]]) for arm, (f, t) in self._sensor_slices.items()}
        tool = {arm: self._tool_gravity_reading(arm) for arm in ARMS} if self.gravity_compensation else None
        self._wrench.append(readings, tool)

    def _tool_gravity_reading(self, arm: str) -> np.ndarray:
        """What the wrist sensor reads from the weight of the hand below it at its current pose (force,
        torque in the sensor frame). A real F/T driver tares this with the tool's mass and centre of mass;
        MuJoCo's force sensor reports minus the gravity wrench of the sensor body's subtree."""
        model, data = self.sim.model._model, self.sim.data._data
        site, body = self._sensor_site[arm]
        weight = model.opt.gravity * model.body_subtreemass[body]
        rot = data.site_xmat[site].reshape(3, 3)
        lever = data.subtree_com[body] - data.site_xpos[site]
        return -np.concatenate([rot.T @ weight, rot.T @ np.cross(lever, weight)])

    def _post_action(self, action):
        reward, done, info = super()._post_action(action)
        self._task_step()
        settled = self._update_stillness()
        over, success, reason = self._task_outcome(settled)
        if reason is not None and not over and self.end_on_failure:
            over = True  # an unrecoverable failure (e.g. overcount): stop early
        if self._force_limit_exceeded():
            over, success, reason = True, False, "force_limit"  # a real arm's protective stop
        if not over and self.timestep >= self.horizon:
            over, success, reason = True, False, reason or "timeout"
        if over:
            self.outcome = (bool(success), None if success else (reason or "failed"))
        self.done = bool(over or done)
        info = dict(info)
        info.update(
            time=self.episode_time,
            events=self.task_event_counts(),
            settled=settled,
            success=self.outcome[0] if self.outcome else False,
            failure_reason=self.outcome[1] if self.outcome else None,
        )
        return float(success) if over else 0.0, self.done, info

    def geom_mask(self, geom_ids) -> np.ndarray:
        """A set of geoms as a boolean mask over the model's geom ids, the form `geoms_touch` takes: it runs at
        every substep, and indexing a mask costs a fraction of `np.isin` on the contact list."""
        mask = np.zeros(self.sim.model.ngeom, dtype=bool)
        mask[np.asarray(geom_ids, dtype=np.int64)] = True
        return mask

    def named_geom_mask(self, names) -> np.ndarray:
        """`geom_mask` of the geoms with these names."""
        return self.geom_mask([self.sim.model.geom_name2id(n) for n in names])

    def geoms_touch(self, mask_a: np.ndarray, mask_b: np.ndarray) -> bool:
        """Whether any geom of set A is in contact with any of set B now (masks from `geom_mask`)."""
        n = self.sim.data.ncon
        if n == 0:
            return False
        contact = self.sim.data.contact
        g1, g2 = contact.geom1[:n], contact.geom2[:n]
        return bool(np.any((mask_a[g1] & mask_b[g2]) | (mask_a[g2] & mask_b[g1])))

    def _hand_positions(self) -> np.ndarray:
        return np.stack([self.sim.data.site_xpos[site] for site in self._eef_site.values()])

    def _update_stillness(self) -> bool:
        """The right gripper open and both hands within `still_radius` of where they were when the still
        window began, for `still_duration_s`, once the task has started: a stopped robot, not a slow one
        (a hand creeping at 1 cm/s leaves a 4 mm radius in under half a second)."""
        hands = self._hand_positions()
        drift = np.linalg.norm(hands - self._still_anchor, axis=1).max()
        open_ = self.gripper_openings()[0] >= self.gripper_open_threshold
        if self._task_started() and open_ and drift <= self.still_radius:
            self._still_steps += 1
            self._longest_still_steps = max(self._longest_still_steps, self._still_steps)
        else:
            self._still_steps = 0
            self._still_anchor = hands
        return self._still_steps >= round(self.still_duration_s * self.control_freq)

    def _force_limit_exceeded(self) -> bool:
        """Either wrist's contact force (noise-free, tool weight tared) above `force_limit` for every sample
        of the last `force_limit_window_s`: a sustained push, not an impact transient."""
        n = self._force_window
        if self._wrench.count < n:
            return False
        for arm in ARMS:
            held = float(np.linalg.norm(self._wrench.history(arm, clean=True)[-n:, :3], axis=1).min())
            self.peak_force[arm] = max(self.peak_force[arm], held)
        return self.force_limit is not None and max(self.peak_force.values()) > self.force_limit

    # ----------------------------------------------------------------- observations
    @property
    def episode_time(self) -> float:
        return self._substep * self.model_timestep

    def gripper_openings(self) -> np.ndarray:
        qpos = self.sim.data.qpos
        return np.array([np.clip((qpos[i[0]] - qpos[i[1]]) / PANDA_FINGER_SPAN, 0.0, 1.0) for i in self._finger_qpos])

    def joint_state(self) -> np.ndarray:
        qpos = self.sim.data.qpos
        return np.concatenate([qpos[self._arm_qpos[0]], qpos[self._arm_qpos[1]], self.gripper_openings()]).astype(np.float32)

    def eef_pose(self) -> np.ndarray:
        """[right pos(3), right quat xyzw(4), left pos(3), left quat xyzw(4)] in the world frame."""
        parts = []
        for site in self._eef_site.values():
            parts += [self.sim.data.site_xpos[site], T.mat2quat(self.sim.data.site_xmat[site].reshape(3, 3))]
        return np.concatenate(parts).astype(np.float32)

    def render_view(self, key: str, height: int | None = None, width: int | None = None) -> np.ndarray:
        h, w = height or self.camera_height, width or self.camera_width
        img = self.sim.render(camera_name=CAMERAS[key], height=h, width=w, depth=False)
        return np.ascontiguousarray(img[::-1])  # MuJoCo renders bottom-up; store top-down (OpenCV)

    def wrench_history(self, arm: str = "right", clean: bool = False, tool_weight: bool = False) -> np.ndarray:
        """The wrist's samples so far, (count, 6). `tool_weight=True` adds back the hand's weight that
        gravity compensation tared (the uncompensated sensor stream); a copy then, else a view."""
        return self._wrench.history(arm, clean, with_tool=tool_weight)

    def wrench_times(self) -> np.ndarray:
        return self._wrench.times()

    def _get_observations(self, force_update=False):
        # The last substep of every control step takes a wrench sample after a forward pass (see
        # _update_observables), so positions, images and the stored flat state describe the same instant.
        count = self._wrench.count
        new = slice(self._last_obs_sample + 1, count)
        self._last_obs_sample = count - 1
        obs = OrderedDict(
            joint_state=self.joint_state(),
            eef_pose=self.eef_pose(),
            object_state=self.visible_object_state().astype(np.float32),
            time=np.float64(self.episode_time),
            instruction=self.instruction,
            wrench_index=np.int64(count - 1),
            wrench_new={arm: self._wrench.history(arm)[new].copy() for arm in ARMS},
            # ground truth, hidden from every paper policy: only the diagnostic memory=event_oracle reads it
            events_so_far=dict(self.task_event_counts()),
        )
        for key in self.camera_keys:
            obs[f"{key}_rgb"] = self.render_view(key)
        return obs

    # ----------------------------------------------------------------- stored episodes
    def set_flat_state(self, state: np.ndarray) -> None:
        """Restore a stored flattened MuJoCo state (after a reset with the episode's layout).

        It restores time, positions and velocities, hence observations and images, exactly. It does not
        restore the actuator commands or the contact solver's warm start, and the wrist sensors read the
        constraint forces these produce, so the wrench at a restored instant can differ from the stored
        sample by a few newtons. To get the stored wrench back, replay the episode: reset with its seed,
        target and layout and step its actions (tests/tasks/test_task_rules.py)."""
        self.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
        self.sim.forward()

    def flat_state(self) -> np.ndarray:
        return self.sim.get_state().flatten()

    def reward(self, action=None):
        return 0.0

    def _check_success(self):
        return bool(self.outcome and self.outcome[0])
