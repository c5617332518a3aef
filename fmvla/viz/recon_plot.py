"""Force-VAE reconstruction figure: input vs reconstruction per channel, memory events marked."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

WRENCH_NAMES = ("fx", "fy", "fz", "tx", "ty", "tz")


def channel_names(channels: int) -> list[str]:
    if channels == len(WRENCH_NAMES):
        return list(WRENCH_NAMES)
    return [f"ch{i}" for i in range(channels)]


def plot_reconstructions(examples, recons, out: Path, *, rate: float = 30.0, channels=(0, 1, 2),
                         title: str = "") -> Path:
    """examples: PlotExample list; recons: matching (T, C) arrays. One row per example, one column per channel."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    channels = [c for c in channels if c < examples[0].frames.shape[1]] or [0]
    names = channel_names(examples[0].frames.shape[1])
    fig = Figure(figsize=(4.0 * len(channels), 2.2 * len(examples)), layout="constrained")
    axes = fig.subplots(len(examples), len(channels), squeeze=False)
    for row, (ex, rec) in enumerate(zip(examples, recons)):
        t = np.arange(len(ex.frames)) / rate
        for col, c in enumerate(channels):
            ax = axes[row, col]
            ax.plot(t, ex.frames[:, c], lw=1.0, label="input")
            ax.plot(t, rec[:, c], lw=1.0, label="reconstruction")
            for k, fr in enumerate(ex.event_frames):
                ax.axvline(fr / rate, color="C3", ls="--", lw=0.8, label="event" if k == 0 else None)
            ax.set_title(f"{ex.label}: {names[c]}", fontsize=8)
            if row == len(examples) - 1:
                ax.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=7, loc="upper left")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.savefig(out, dpi=90)
    return out
