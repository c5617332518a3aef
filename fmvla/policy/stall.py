"""Sampling out of a stall: a re-plan at temperature 1 once the hands have held still longer than the demos do.

With positions from the flow's path from the noise's mean (`sample_temperature=0`), a policy decides
deterministically, so where the demos wait a random time before moving on (the cups expert's dwell at the
hover), the chunk from the noise's mean can say "wait" at every re-plan and the hands never move again
(experiments/README.md, session 41). The demos never hold still longer than their longest wait; a policy
that has is outside them. `unstick_s` makes each re-plan after such a stall sample at temperature 1 on every
channel, as the policy was trained, until the hands move.
"""

from __future__ import annotations

import numpy as np

from fmvla.utils import optional_seconds

STILL_RADIUS_M = 0.01  # both hands within this of where the still stretch began: held still


def check_unstick(value) -> float | None:
    """The `unstick_s` setting as seconds > 0 (None: off), refused otherwise."""
    return optional_seconds(value, "unstick_s")


class StallWatch:
    """Counts the observed steps for which both hands have stayed within `radius_m` of one anchor."""

    def __init__(self, stall_steps: int, radius_m: float = STILL_RADIUS_M):
        if stall_steps < 1:
            raise ValueError(f"StallWatch: stall_steps={stall_steps}: expected >= 1")
        self.stall_steps, self.radius_m = int(stall_steps), float(radius_m)
        self.reset()

    def reset(self) -> None:
        self._anchor: np.ndarray | None = None
        self.still_steps = 0

    def observe(self, hands: np.ndarray) -> None:
        """One control step's hand positions (2, 3)."""
        hands = np.asarray(hands, dtype=np.float64)
        if self._anchor is None or np.linalg.norm(hands - self._anchor, axis=-1).max() > self.radius_m:
            self._anchor, self.still_steps = hands.copy(), 0
        else:
            self.still_steps += 1

    @property
    def stalled(self) -> bool:
        return self.still_steps >= self.stall_steps
