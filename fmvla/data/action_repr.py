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
"""

from __future__ import annotations

import numpy as np

from fmvla.shapes import ACTION_POS_DIMS, POS_SCALE

ACTION_REPRS = ("delta", "chunk_relative")
POS_DIMS = ACTION_POS_DIMS
HAND_POS = (slice(0, 3), slice(7, 10))  # the hands' positions in eef_pose [right pos, quat, left pos, quat]


def check_action_repr(name: str) -> str:
    if name not in ACTION_REPRS:
        raise ValueError(f"action_repr must be one of {ACTION_REPRS}, got {name!r}")
    return name


def hand_positions(eef_pose) -> np.ndarray:
    """(..., 14) end-effector poses -> (..., 2, 3) hand positions, right then left."""
    eef_pose = np.asarray(eef_pose, dtype=np.float64)
    return np.stack([eef_pose[..., s] for s in HAND_POS], axis=-2)


def commanded_goals(actions, hand_pos) -> np.ndarray:
    """Per step, the OSC position goal each arm was commanded: hand position + POS_SCALE x action, (T, 2, 3)."""
    actions = np.asarray(actions, dtype=np.float64)
    return np.asarray(hand_pos, dtype=np.float64) + POS_SCALE * np.stack([actions[..., s] for s in POS_DIMS], -2)


def to_chunk_relative(actions, goals, start_pos) -> np.ndarray:
    """A chunk of per-step env actions (H, 14) and their commanded goals (H, 2, 3) -> the chunk_relative
    chunk: position parts replaced by goal minus the chunk-start hand position `start_pos` (2, 3)."""
    out = np.array(actions, dtype=np.float64)
    rel = np.asarray(goals, dtype=np.float64) - np.asarray(start_pos, dtype=np.float64)
    for arm, s in enumerate(POS_DIMS):
        out[..., s] = rel[..., arm, :]
    return out


def to_env_action(row, start_pos, current_pos) -> np.ndarray:
    """One chunk_relative row (14,) -> the env action for this step, given the hand positions at the
    chunk's start and now (each (2, 3)); position parts clipped to the action space like any action."""
    out = np.array(row, dtype=np.float64)
    goal = np.asarray(start_pos, dtype=np.float64) + np.stack([out[s] for s in POS_DIMS])
    step = (goal - np.asarray(current_pos, dtype=np.float64)) / POS_SCALE
    for arm, s in enumerate(POS_DIMS):
        out[s] = step[arm]
    return np.clip(out, -1.0, 1.0)
