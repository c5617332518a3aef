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

Both goal representations share everything but the origin (`chunk_origin`).
"""

from __future__ import annotations

import numpy as np

from fmvla.shapes import ACTION_POS_DIMS, POS_SCALE

ACTION_REPRS = ("delta", "chunk_relative", "chunk_absolute")
GOAL_REPRS = ("chunk_relative", "chunk_absolute")  # chunks of position goals, executed with to_env_action
POS_DIMS = ACTION_POS_DIMS
HAND_POS = (slice(0, 3), slice(7, 10))  # the hands' positions in eef_pose [right pos, quat, left pos, quat]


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
    raise ValueError(f"chunk_origin: {name!r} is not a goal representation {GOAL_REPRS}")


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


def shift_positions(chunk, offset) -> np.ndarray:
    """A goal chunk (H, 14) with `offset` (2, 3) added to each arm's position part: to the world frame
    from its origin (offset = origin) and back (offset = -origin)."""
    out = np.array(chunk, dtype=np.float64)
    offset = np.asarray(offset, dtype=np.float64)
    for arm, s in enumerate(POS_DIMS):
        out[..., s] += offset[arm]
    return out


def to_env_action(row, origin, current_pos) -> np.ndarray:
    """One goal-chunk row (14,) -> the env action for this step, given the chunk's origin (`chunk_origin`)
    and the hand positions now (each (2, 3)); position parts clipped to the action space like any action."""
    out = np.array(row, dtype=np.float64)
    goal = np.asarray(origin, dtype=np.float64) + np.stack([out[s] for s in POS_DIMS])
    step = (goal - np.asarray(current_pos, dtype=np.float64)) / POS_SCALE
    for arm, s in enumerate(POS_DIMS):
        out[s] = step[arm]
    return np.clip(out, -1.0, 1.0)
