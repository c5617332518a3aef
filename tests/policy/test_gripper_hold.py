"""The gripper hold (fmvla.policy.gripper_hold): a changed open/close command is kept for hold_steps steps,
and only the rows that ran move the hold's state."""

import numpy as np
import pytest

from fmvla.policy.gripper_hold import GripperHold, check_gripper_hold


def _chunk(right, left=None):
    """A (H, 14) chunk whose gripper channels (6 and 13) are the given commands, other channels their row index."""
    rows = np.tile(np.arange(len(right), dtype=float)[:, None], (1, 14))
    rows[:, 6] = right
    rows[:, 13] = left if left is not None else -1.0
    return rows


def test_a_change_is_kept_for_the_hold_and_released_after_it():
    hold = GripperHold(3, (6, 13))
    out = hold.apply(_chunk([-1, 0.8, -0.9, 0.7, -0.5, -0.6, 0.9]), step=0)
    # the first command is no change; the close at 1 holds 2 with its own command (3 agrees and keeps its
    # value); 4, 3 steps after 1, opens again, and that change holds 6
    np.testing.assert_array_equal(out[:, 6], [-1, 0.8, 0.8, 0.7, -0.5, -0.6, -0.5])
    np.testing.assert_array_equal(out[:, 13], -1.0)  # the left gripper never changed
    np.testing.assert_array_equal(np.delete(out, [6, 13], 1), np.delete(_chunk([0] * 7), [6, 13], 1))


def test_a_chunk_resumes_from_the_rows_that_ran_not_from_the_whole_last_chunk():
    hold = GripperHold(4, (6, 13))
    hold.apply(_chunk([-1, -1, -1, 1, 1, 1]), step=10)  # plans a close at 13, but only rows 10-12 run
    np.testing.assert_array_equal(hold.apply(_chunk([-1, -1, 1, 1]), step=13)[:, 6], [-1, -1, 1, 1])
    # a second plan for step 13 starts from the same state (open), and its close at 13 holds 14-16
    np.testing.assert_array_equal(hold.apply(_chunk([1, -1, -1, -1]), step=13)[:, 6], [1, 1, 1, 1])
    # rows 13 and 14 of that plan ran: closed since 13, so the open waits until 17
    np.testing.assert_array_equal(hold.apply(_chunk([-1, -1, -1]), step=15)[:, 6], [1, 1, -1])
    # the rows that ran, two grippers each: 3 + 0 + 2, of which the hold replaced one (row 14)
    assert hold.replaced_fraction == pytest.approx(1 / 10)


def test_a_hold_of_one_step_changes_nothing_and_reset_forgets():
    chunk = _chunk([-1, 1, -1, 1, -1], [1, -1, 1, -1, 1])
    np.testing.assert_array_equal(GripperHold(1, (6, 13)).apply(chunk, step=0), chunk)
    long = GripperHold(100, (6, 13))
    long.apply(_chunk([-1, 1]), step=0)  # closed since step 1
    long.reset()
    out = long.apply(chunk, step=2)  # without the reset, the open at 2 would be held closed
    np.testing.assert_array_equal(out[:, 6], [-1, 1, 1, 1, 1])
    np.testing.assert_array_equal(out[:, 13], [1, -1, -1, -1, -1])


@pytest.mark.parametrize("value", [0, -1.0, float("nan"), "long"])
def test_a_bad_hold_is_refused_with_its_name(value):
    with pytest.raises(ValueError, match="gripper_hold_s="):
        check_gripper_hold(value)
    assert check_gripper_hold(None) is None and check_gripper_hold("0.5") == 0.5
