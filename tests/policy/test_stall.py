"""The stall watch behind `unstick_s`: how long both hands have held still."""

from __future__ import annotations

import numpy as np
import pytest

from fmvla.policy.stall import STILL_RADIUS_M, StallWatch, check_unstick


def test_still_steps_count_from_an_anchor_and_restart_when_either_hand_leaves_it():
    watch = StallWatch(stall_steps=3)
    hands = np.zeros((2, 3))
    drift = 0.4 * STILL_RADIUS_M  # a slow drift: each step inside the radius, the sum of two outside it
    watch.observe(hands)
    seen = []
    for k in range(1, 4):
        watch.observe(hands + [[0.0, 0.0, 0.0], [0.0, 0.0, drift * min(k, 2)]])
        seen.append((watch.still_steps, watch.stalled))
    assert seen == [(1, False), (2, False), (3, True)]  # 0.8 x the radius from the anchor: still
    watch.observe(hands + [[0.0, 1.1 * STILL_RADIUS_M, 0.0], [0.0, 0.0, 0.0]])  # the right hand leaves it
    assert (watch.still_steps, watch.stalled) == (0, False)
    watch.reset()
    watch.observe(hands)
    assert watch.still_steps == 0


@pytest.mark.parametrize("value", [0, -1.0, "soon", float("nan")])
def test_bad_settings_are_refused_by_name(value):
    with pytest.raises(ValueError, match="unstick_s="):
        check_unstick(value)
    assert check_unstick(None) is None and check_unstick("2.5") == 2.5
