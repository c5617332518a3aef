"""How a policy's action chunk is expressed, and its conversion to and from the env's per-step commands.

The env takes per-step OSC deltas: each step's position part moves the OSC goal to the hand's current
position plus `POS_SCALE` x the action (robosuite's OSC_POSE input scaling). Two representations of a
chunk of H steps starting at obs t:

- ``delta``: the env's own per-step actions, as stored (what pi0.5 calls actions relative to the
  current state; the default, the paper's setting).
- ``chunk_relative``: for each step k, the position goal the expert commanded at step t + k, relative to
  the hand's position at the chunk's start (each arm; openpi's DeltaActions idea, with position targets
  instead of velocity-like commands as diffusion_policy found better for chunked policies). "Go to the
  sponge" becomes the sponge's offset from the hand, a near-linear function of the observation.
  Rotation deltas and gripper commands stay as stored. At execution each row is turned back into the
  step's OSC delta from the hand's position at that moment (`to_env_action`), so a chunk executed on
  the states it was recorded from gives back the recorded actions exactly (tested).
- ``chunk_absolute``: the same position goals in the env's world frame (the origin is zero instead of the
  chunk-start hand position; diffusion_policy's absolute position targets). "Go to the sponge" is then
  the sponge's position itself, independent of where the hand is; executed the same way.
- ``chunk_dual``: both at once, one chunk row of 20 = the chunk_absolute row (14) followed by the
  chunk_relative positions of both arms (6). At execution (`select_dual`) the relative goals are used
  when they move less than a few millimetres over the chunk (the robot is holding still), else the
  absolute ones: an absolute goal's error does not add up over a reach but must reproduce the hand's
  own position to millimetres to hold it, a relative goal holds with zeros but drifts over a reach
  (experiments/README.md, wipe and cups DART section).

The goal representations share everything but the origin (`chunk_origin`).
"""

from __future__ import annotations

import numpy as np

from fmvla.shapes import ACTION_DIM, ACTION_POS_DIMS, POS_SCALE

ACTION_REPRS = ("delta", "chunk_relative", "chunk_absolute", "chunk_dual")
GOAL_REPRS = ("chunk_relative", "chunk_absolute", "chunk_dual")  # position goals, executed with to_env_action
POS_DIMS = ACTION_POS_DIMS
HAND_POS = (slice(0, 3), slice(7, 10))  # the hands' positions in eef_pose [right pos, quat, left pos, quat]
DUAL_RELATIVE = slice(ACTION_DIM, ACTION_DIM + 6)  # a chunk_dual row's relative positions, right arm then left


def check_action_repr(name: str) -> str:
    if name not in ACTION_REPRS:
        raise ValueError(f"action_repr must be one of {ACTION_REPRS}, got {name!r}")
    return name


def is_goal_repr(name: str) -> bool:
    """Whether a chunk in this representation holds position goals (its rows need `to_env_action`)."""
    return name in GOAL_REPRS


def chunk_origin(name: str, start_pos) -> np.ndarray:
    """What a goal chunk's positions are relative to, (2, 3): the chunk-start hand positions `start_pos`
    for chunk_relative, the world origin for chunk_absolute."""
    start_pos = np.asarray(start_pos, dtype=np.float64)
    if name == "chunk_relative":
        return start_pos
    if name == "chunk_absolute":
        return np.zeros_like(start_pos)
    if name == "chunk_dual":
        raise ValueError("chunk_origin: a chunk_dual chunk has both origins; select_dual picks the one executed")
    raise ValueError(f"chunk_origin: {name!r} is not a goal representation {GOAL_REPRS}")


def chunk_width(name: str) -> int:
    """Values per chunk row the policy predicts in this representation."""
    return ACTION_DIM + 6 if check_action_repr(name) == "chunk_dual" else ACTION_DIM


def hand_positions(eef_pose) -> np.ndarray:
    """(..., 14) end-effector poses -> (..., 2, 3) hand positions, right then left."""
    eef_pose = np.asarray(eef_pose, dtype=np.float64)
    return np.stack([eef_pose[..., s] for s in HAND_POS], axis=-2)


def commanded_goals(actions, hand_pos) -> np.ndarray:
    """Per step, the OSC position goal each arm was commanded: hand position + POS_SCALE x action, (T, 2, 3)."""
    actions = np.asarray(actions, dtype=np.float64)
    return np.asarray(hand_pos, dtype=np.float64) + POS_SCALE * np.stack([actions[..., s] for s in POS_DIMS], -2)


def to_goal_chunk(actions, goals, origin) -> np.ndarray:
    """A chunk of per-step env actions (H, 14) and their commanded goals (H, 2, 3) -> the goal chunk:
    position parts replaced by goal minus `origin` (2, 3; `chunk_origin`)."""
    out = np.array(actions, dtype=np.float64)
    rel = np.asarray(goals, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    for arm, s in enumerate(POS_DIMS):
        out[..., s] = rel[..., arm, :]
    return out


def goal_chunk_target(name: str, actions, goals, start_pos) -> np.ndarray:
    """The training target of a goal representation from per-step env actions (H, 14), their commanded
    goals (H, 2, 3) and the hand positions at the chunk's start (2, 3): (H, chunk_width(name))."""
    if name != "chunk_dual":
        return to_goal_chunk(actions, goals, chunk_origin(name, start_pos))
    absolute = to_goal_chunk(actions, goals, np.zeros((2, 3)))
    relative = np.asarray(goals, dtype=np.float64) - np.asarray(start_pos, dtype=np.float64)
    return np.concatenate([absolute, relative.reshape(len(absolute), 6)], axis=-1)


def chunk_motion(chunk) -> float:
    """How far a goal chunk's position goals move over the chunk, m: the largest distance of either hand's
    goal from its first one (not from the hand: OSC holds a hand a few mm off its goal, so a still
    chunk's goals are constant but not zero)."""
    chunk = np.asarray(chunk)
    return float(max(np.linalg.norm(chunk[:, s] - chunk[:1, s], axis=1).max() for s in POS_DIMS))


def select_dual(chunk, start_pos, hold_m: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """A chunk_dual chunk (H, 20) -> (the goal chunk to execute (H, 14), its origin (2, 3), held): the
    relative goals when they move less than `hold_m` over the chunk, else the absolute ones."""
    chunk = np.asarray(chunk, dtype=np.float64)
    if chunk.ndim != 2 or chunk.shape[1] != ACTION_DIM + 6:
        raise ValueError(f"select_dual: a chunk_dual chunk is (H, {ACTION_DIM + 6}), got {chunk.shape}")
    out = chunk[:, :ACTION_DIM].copy()
    relative = chunk[:, DUAL_RELATIVE].reshape(len(chunk), 2, 3)
    for arm, s in enumerate(POS_DIMS):
        out[:, s] = relative[:, arm]
    if chunk_motion(out) < hold_m:
        return out, np.asarray(start_pos, dtype=np.float64).copy(), True
    return chunk[:, :ACTION_DIM].copy(), np.zeros((2, 3)), False


def shift_positions(chunk, offset) -> np.ndarray:
    """A goal chunk (H, 14) with `offset` (2, 3) added to each arm's position part: to the world frame
    from its origin (offset = origin) and back (offset = -origin)."""
    out = np.array(chunk, dtype=np.float64)
    offset = np.asarray(offset, dtype=np.float64)
    for arm, s in enumerate(POS_DIMS):
        out[..., s] += offset[arm]
    return out


def row_positions(row) -> np.ndarray:
    """A chunk row's position parts, (2, 3): right arm, left arm."""
    row = np.asarray(row, dtype=np.float64)
    return np.stack([row[s] for s in POS_DIMS])


def latched_origin(chunk, last_goal, hold_m: float) -> np.ndarray | None:
    """The origin that starts a still goal chunk (H, 14) at the last commanded goal (2, 3), so a robot that
    holds still keeps one goal instead of re-reading it from each chunk; None when the chunk moves `hold_m`
    or more (or there is no last goal): then the chunk keeps its own origin."""
    if last_goal is None or chunk_motion(chunk) >= hold_m:
        return None
    return np.asarray(last_goal, dtype=np.float64) - row_positions(np.asarray(chunk)[0])


def to_env_action(row, origin, current_pos) -> np.ndarray:
    """One goal-chunk row (14,) -> the env action for this step, given the chunk's origin (`chunk_origin`)
    and the hand positions now (each (2, 3)); position parts clipped to the action space like any action."""
    out = np.array(row, dtype=np.float64)
    goal = np.asarray(origin, dtype=np.float64) + row_positions(out)
    step = (goal - np.asarray(current_pos, dtype=np.float64)) / POS_SCALE
    for arm, s in enumerate(POS_DIMS):
        out[s] = step[arm]
    return np.clip(out, -1.0, 1.0)
