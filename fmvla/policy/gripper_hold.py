"""A minimum hold of each gripper's executed open/close command (hysteresis at execution).

Near a grasp or a release the demos hold both "close now" and "not yet", so independent chunk samples every
few steps can flip a gripper between open and closed before the fingers ever close (experiments/README.md,
wipe at H = 16). With a hold, once a gripper's executed command changes sign (-1 open, +1 close: the env's
convention), that sign is kept for `hold_steps` steps; a chunk row of the other sign inside that time is
executed with the command that made the change.

Only the rows that were executed may move the hold's state, and the policy learns how many were only at the
next re-plan (from the steps it observed in between), so each chunk keeps its rows' states and the next one
starts from the state after the rows that ran.
"""

from __future__ import annotations

import numpy as np

from fmvla.utils import optional_seconds


def check_gripper_hold(value) -> float | None:
    """The `gripper_hold_s` setting as seconds > 0 (None: off), refused otherwise."""
    return optional_seconds(value, "gripper_hold_s")


class GripperHold:
    """Hysteresis on the gripper channels `dims` of executed chunk rows, one row per control step."""

    def __init__(self, hold_steps: int, dims: tuple[int, ...]):
        if hold_steps < 1:
            raise ValueError(f"GripperHold: hold_steps={hold_steps}: expected >= 1")
        self.hold_steps, self.dims = int(hold_steps), tuple(dims)
        self.reset()

    def reset(self) -> None:
        n = len(self.dims)
        # per gripper: executed sign (0: nothing executed yet), the step it took that sign, the command then, and
        # the rows the hold replaced; a plan of no rows stands for the episode's start
        start = (np.zeros(n), np.full(n, -10**9), np.zeros(n), np.zeros(n, int))
        self._plan: tuple[int, list] = (0, [start])  # (first step of the latest chunk, state before each row + after)
        self._replaced = self._rows = 0  # gripper commands the hold replaced / gripper commands, of the rows that ran

    def _state_at(self, step: int):
        """The state after the latest chunk's rows that ran before `step` (all of it if it ran out)."""
        first, states = self._plan
        ran = min(max(step - first, 0), len(states) - 1)
        self._replaced += int(states[ran][3].sum())
        self._rows += ran * len(self.dims)
        return tuple(a.copy() for a in states[ran][:3])

    @property
    def replaced_fraction(self) -> float:
        """The share of executed gripper commands the hold replaced (the rows known to have run so far)."""
        return self._replaced / max(self._rows, 1)

    def apply(self, chunk: np.ndarray, step: int) -> np.ndarray:
        """`chunk` (H, action_dim) whose row k runs at control step `step + k` -> the chunk as it will execute."""
        sign, since, command = self._state_at(step)
        out = np.array(chunk, dtype=np.float64, copy=True)
        replaced = np.zeros(len(self.dims), int)
        states = [(sign.copy(), since.copy(), command.copy(), replaced.copy())]
        for k, row in enumerate(out):
            t = step + k
            for j, d in enumerate(self.dims):
                wanted = 1.0 if row[d] > 0 else -1.0
                if wanted == sign[j]:
                    continue
                if sign[j] == 0:  # the first command executed is not a change: nothing to hold yet
                    sign[j], command[j] = wanted, row[d]
                elif t - since[j] >= self.hold_steps:
                    sign[j], since[j], command[j] = wanted, t, row[d]
                else:
                    row[d] = command[j]
                    replaced[j] += 1
            # the cumulative count of replaced rows travels with each state, so only rows that ran are counted
            states.append((sign.copy(), since.copy(), command.copy(), replaced.copy()))
        self._plan = (step, states)
        return out
