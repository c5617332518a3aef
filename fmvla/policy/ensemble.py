"""Temporal ensembling of overlapping action chunks (ACT, Zhao et al. 2023).

A policy that re-plans every few steps predicts each control step several times: once in every chunk
that covers it. Executing only the newest chunk lets independent flow samples disagree from one re-plan
to the next (near a grasp, "close now" and "not yet" are both in the demos, and the gripper command
flips between them). Ensembling executes, for each step, the weighted mean of every prediction made for
it so far, with ACT's weights: a prediction made `a` control steps after the oldest one still covering
the step weighs exp(-m * a). m > 0 weighs older predictions more (ACT's choice, m = 0.01 per step: the
command changes smoothly), m = 0 is the plain mean, m < 0 favours the newest.

Rows must be in a frame that does not move with the chunk (world-frame goals, or per-step actions):
the caller converts goal chunks relative to their start pose before and after (fmvla.policy.runtime).
"""

from __future__ import annotations

import math

import numpy as np


def check_decay(m) -> float | None:
    """The ensembling option as configs give it: null (off) or a finite float."""
    if m is None:
        return None
    if isinstance(m, bool) or not isinstance(m, (int, float)) or not math.isfinite(float(m)):
        raise ValueError(f"temporal_ensemble={m!r}: expected null (off) or a finite number, the weight decay m "
                         "(a prediction made a steps after the oldest weighs exp(-m a); ACT uses 0.01)")
    return float(m)


class TemporalEnsemble:
    """The chunks predicted so far in an episode; `add(step, chunk)` returns the chunk to execute from `step`."""

    def __init__(self, decay: float):
        self.decay = float(decay)
        self.reset()

    def reset(self) -> None:
        self._chunks: list[tuple[int, np.ndarray]] = []  # (the step each was predicted at, its rows), oldest first

    def add(self, step: int, chunk) -> np.ndarray:
        """Record `chunk` (H, D) predicted at control step `step` and return, for each of its rows k, the
        weighted mean over every recorded prediction for step + k. A second prediction at the same step
        replaces the first (re-sampling without a new observation)."""
        chunk = np.asarray(chunk, dtype=np.float64)
        if self._chunks and step < self._chunks[-1][0]:
            raise ValueError(f"TemporalEnsemble.add: step {step} is before the last chunk's {self._chunks[-1][0]} "
                             "(reset() between episodes)")
        # chunks that end before this step cannot vote on any row of the new one
        self._chunks = [(s, c) for s, c in self._chunks if s < step and s + len(c) > step] + [(step, chunk)]
        out = np.empty_like(chunk)
        for k in range(len(chunk)):
            t = step + k
            voters = [(s, c[t - s]) for s, c in self._chunks if t - s < len(c)]
            ages = np.array([s - voters[0][0] for s, _ in voters], dtype=np.float64)
            weights = np.exp(-self.decay * ages)
            out[k] = weights @ np.stack([row for _, row in voters]) / weights.sum()
        return out
