"""experiments/hybrid_goals.py: a goal chunk counts as holding when its goals stay put, wherever they are."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))

from hybrid_goals import chunk_motion  # noqa: E402


def test_chunk_motion_is_the_goals_spread_not_their_offset_from_the_hand():
    still = np.zeros((16, 14))
    still[:, 0:3] = (0.004, -0.003, 0.002)  # a constant offset: OSC holds the hand a few mm off its goal
    still[:, 7:10] = (0.01, 0.0, 0.0)
    assert chunk_motion(still) == 0.0
    moving = still.copy()
    moving[:, 9] += np.linspace(0.0, 0.02, 16)  # the left hand's goal rises 2 cm over the chunk
    assert np.isclose(chunk_motion(moving), 0.02)
    moving[:, 6] = 1.0  # the gripper command is not a position
    assert np.isclose(chunk_motion(moving), 0.02)
