"""Shared pieces of the scripted phase-machine experts: turning target poses into OSC delta actions.

An expert plans in absolute world poses (where each hand should be); `pose_action` turns that into
the env's 14-d delta action, limiting the commanded speed. Experts may read privileged simulator
state (object poses, button depth): they play the role of the paper's teleoperator, not a policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import robosuite.utils.transform_utils as T

from fmvla.shapes import ACTION_DIM, POS_SCALE, ROT_SCALE

GRIP_OPEN, GRIP_CLOSE = -1.0, 1.0
DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # gripper pointing at the table


@dataclass
class HandTarget:
    pos: np.ndarray
    rot: np.ndarray = field(default_factory=lambda: DOWN)
    grip: float = GRIP_OPEN
    max_speed: float = 0.25  # m/s


def hand_action(cur_pos, cur_quat_xyzw, target: HandTarget, control_freq: float, push: float = 0.0) -> np.ndarray:
    """7-d action for one hand: speed-limited step towards the target pose, plus the gripper command.

    `push` extends the commanded step along the direction of motion beyond the target: OSC is a spring
    on the (achieved pose + delta) goal, so pressing against a stiff object needs a goal past it.
    """
    step = np.asarray(target.pos, dtype=float) - cur_pos
    max_step = target.max_speed / control_freq
    norm = np.linalg.norm(step)
    if norm > max_step:
        step *= max_step / norm
    if push and norm > 1e-9:
        step += push * (np.asarray(target.pos) - cur_pos) / norm
    rot_err = T.quat2axisangle(T.mat2quat(target.rot @ T.quat2mat(cur_quat_xyzw).T))
    return np.concatenate([np.clip(step / POS_SCALE, -1, 1), np.clip(rot_err / ROT_SCALE, -1, 1), [target.grip]])


def bimanual_action(env, right: HandTarget, left: HandTarget, right_push: float = 0.0) -> np.ndarray:
    pose = env.eef_pose()
    action = np.concatenate([
        hand_action(pose[0:3], pose[3:7], right, env.control_freq, right_push),
        hand_action(pose[7:10], pose[10:14], left, env.control_freq),
    ])
    assert action.shape == (ACTION_DIM,)
    return action


def hand_pos(env, arm: str) -> np.ndarray:
    pose = env.eef_pose()
    return pose[0:3].astype(float) if arm == "right" else pose[7:10].astype(float)


class PhaseExpert:
    """A scripted expert as a list of phases; each phase returns an action or None when it is finished."""

    def __init__(self, env, rng: np.random.Generator):
        self.env = env
        self.rng = rng
        self.phase = 0
        self.phase_steps = 0
        self.left_home = hand_pos(env, "left")
        # each hand's orientation at the start: an expert that keeps it sends no rotation at all (a policy
        # then need not learn a large, clipped turn in the first second that nothing in the task asks for)
        pose = env.eef_pose()
        self.start_rot = {"right": T.quat2mat(pose[3:7]), "left": T.quat2mat(pose[10:14])}
        self.phase_log: list[tuple[str, float]] = []  # (phase name, episode time it started)
        self.plan = self.build_plan(env.target)

    def build_plan(self, target: int) -> list:
        """The episode's phases for instruction `target` (draws its random parameters from self.rng)."""
        raise NotImplementedError

    def possible_phases(self) -> list[str]:
        """Every phase name a plan of this expert's config has for some target of the task: a noise config
        names phases for a whole dataset, whose episodes plan different branches or counts. Replanning draws
        from a throwaway stream, and the expert's state is restored, so this episode stays as it was."""
        own_state = dict(self.__dict__)
        try:
            names = []
            for target in self.env.targets:
                self.rng = np.random.default_rng(0)
                names += [name for name, _ in self.build_plan(target)]
            return list(dict.fromkeys(names))
        finally:
            self.__dict__.clear()
            self.__dict__.update(own_state)

    @property
    def phase_name(self) -> str:
        return self.plan[min(self.phase, len(self.plan) - 1)][0]

    @property
    def finished(self) -> bool:
        """Every phase done: the expert only holds still now, for the env's end-of-episode rule."""
        return self.phase >= len(self.plan)

    def act(self) -> np.ndarray:
        while self.phase < len(self.plan):
            _, phase_fn = self.plan[self.phase]
            if self.phase_steps == 0:
                self.phase_log.append((self.plan[self.phase][0], float(self.env.episode_time)))
            action = phase_fn(self.phase_steps)
            if action is not None:
                self.phase_steps += 1
                return action
            self.phase += 1
            self.phase_steps = 0
        return self.hold_action()

    def hold_action(self) -> np.ndarray:
        raise NotImplementedError

    def left_idle(self) -> HandTarget:
        return HandTarget(self.left_home, self.start_rot["left"], grip=GRIP_OPEN)

    def seconds(self, lo: float, hi: float) -> int:
        """A random duration in control steps."""
        return int(round(self.rng.uniform(lo, hi) * self.env.control_freq))
