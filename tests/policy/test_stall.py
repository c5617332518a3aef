"""The stall watch behind `unstick_s`: how long both hands have held still."""

from __future__ import annotations

import numpy as np
import pytest

from fmvla.policy.stall import STILL_RADIUS_M, StallWatch, check_unstick


def test_still_steps_count_from_an_anchor_and_restart_when_either_hand_leaves_it():
    watch = StallWatch(stall_steps=3)
    hands = np.zeros((2, 3))
    watch.observe(hands)
    seen = []
    for z in (0.4, 0.8, 0.8, 0.8):  # the left hand drifts to 0.8 x the radius from the anchor and stays
        watch.observe(hands + [[0.0, 0.0, 0.0], [0.0, 0.0, z * STILL_RADIUS_M]])
        seen.append((watch.still_steps, watch.stalled))
    assert seen == [(1, False), (2, False), (3, True), (4, True)]
    # a slow drift is not a stall: each step 0.6 x the radius from the last, the second 1.2 x from the anchor
    watch.reset()
    for k in range(3):
        watch.observe(hands + [[0.0, 0.0, 0.0], [0.0, 0.0, 0.6 * k * STILL_RADIUS_M]])
    assert watch.still_steps == 0
    watch.observe(hands + [[0.0, 0.0, 0.0], [0.0, 0.0, 1.2 * STILL_RADIUS_M]])  # 0 from the new anchor
    assert watch.still_steps == 1
    watch.reset()
    watch.observe(hands)
    for _ in range(3):
        watch.observe(hands)
    assert watch.stalled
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
