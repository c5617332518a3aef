"""Does a Stage-1 reconstruction draw the contact events? Scores on the frames around each memory event.

The whole-history MSE is dominated by the long quiet stretches between contacts: a decoder that draws
every episode's baseline and no contact scores well on it. These scores look only at windows around
the ground-truth events (clicks, wipe rounds, cup lifts), where the memory lives.
"""

from __future__ import annotations

import numpy as np


def event_windows(length: int, event_frames, rate: float, before_s: float = 0.2, after_s: float = 0.8) -> np.ndarray:
    """(length,) bool: True on frames within [-before_s, +after_s] of an event."""
    mask = np.zeros(length, dtype=bool)
    lo, hi = int(round(before_s * rate)), int(round(after_s * rate))
    for f in np.asarray(event_frames, dtype=int):
        mask[max(f - lo, 0): max(f + hi, 0)] = True
    return mask


def event_recon_scores(examples, recons, rate: float, **window) -> dict[str, float]:
    """examples: objects with `.frames` (T, C) and `.event_frames`; recons: matching (T, C) arrays.

    event_recon_explained  1 - (squared error in the event windows) / (squared deviation of those frames
                           from their episode's baseline, the median outside the windows): 0 for a
                           decoder that draws the baseline only, 1 for one that draws the contacts exactly
    event_recon_mse        mean squared error per frame and channel in the event windows
    Empty when no example has an event."""
    err = energy = count = 0.0
    for ex, rec in zip(examples, recons):
        x = np.asarray(ex.frames, dtype=np.float64)
        mask = event_windows(len(x), ex.event_frames, rate, **window)
        if not mask.any():
            continue
        baseline = np.median(x[~mask] if (~mask).any() else x, axis=0)
        err += float(((x[mask] - np.asarray(rec)[mask]) ** 2).sum())
        energy += float(((x[mask] - baseline) ** 2).sum())
        count += float(mask.sum() * x.shape[1])
    if not count:
        return {}
    return {"event_recon_explained": 1.0 - err / max(energy, 1e-12), "event_recon_mse": err / count}
