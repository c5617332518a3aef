"""Wrench-and-trajectory figure of one demo, in the style of the paper's trajectory-and-force plot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from fmvla.data.store import demo_name, read_episode

CHANNELS = ("fx", "fy", "fz", "tx", "ty", "tz", "fnorm", "tnorm")
# eef_pose layout: [right pos(3), right quat xyzw(4), left pos(3), left quat(4)] -> z column per arm
EEF_Z_COLUMN = {"right": 2, "left": 9}


def wrench_channel(wrench: np.ndarray, channel: str) -> np.ndarray:
    """One scalar channel of an (N, 6) wrench [fx fy fz tx ty tz]; fnorm/tnorm are |F| and |tau|."""
    if channel not in CHANNELS:
        raise ValueError(f"unknown wrench channel {channel!r}; valid: {', '.join(CHANNELS)}")
    if channel == "fnorm":
        return np.linalg.norm(wrench[:, :3], axis=1)
    if channel == "tnorm":
        return np.linalg.norm(wrench[:, 3:6], axis=1)
    return wrench[:, CHANNELS.index(channel)]


def _pick_events(event_times: dict[str, np.ndarray], events) -> dict[str, np.ndarray]:
    if events is None:
        return dict(sorted(event_times.items()))
    unknown = sorted(set(events) - set(event_times))
    if unknown:
        raise ValueError(f"unknown events {unknown}; this demo has {sorted(event_times)}")
    return {name: event_times[name] for name in events}


def draw_events(ax, event_times: dict[str, np.ndarray], *, label: bool) -> None:
    for i, (name, times) in enumerate(event_times.items()):
        color = f"C{(i + 2) % 10}"  # C0/C1 are the data lines
        for k, t in enumerate(np.asarray(times, dtype=float)):
            ax.axvline(t, color=color, lw=1.0, ls="--", alpha=0.8, label=name if (label and k == 0) else None)
            if label:  # "click 1", "click 2", ... along the top edge of the panel
                ax.text(
                    t,
                    1.0,
                    f" {name} {k + 1}",
                    transform=ax.get_xaxis_transform(),
                    rotation=90,
                    va="top",
                    ha="right",
                    fontsize=7,
                    color=color,
                )


def plot_demo_wrench(path, demo, *, channel="fnorm", arm="right", out=None, events=None) -> Path:
    """Plot one wrench channel (noisy and clean) of `arm`, the arm's eef height, and event times.

    Returns the PNG path (default: <dataset stem>_<demo>_<channel>.png next to the dataset).
    """
    if channel not in CHANNELS:
        raise ValueError(f"unknown wrench channel {channel!r}; valid: {', '.join(CHANNELS)}")
    path = Path(path)
    name = demo_name(demo)
    ep = read_episode(path, name, load_images=False)
    if arm not in ep.wrench:
        raise ValueError(f"unknown arm {arm!r}; this demo has {sorted(ep.wrench)}")
    picked = _pick_events(ep.event_times, events)
    eef = ep.obs.get("eef_pose")

    # A bare Figure (no pyplot) keeps no global state and renders with Agg on savefig.
    fig = Figure(figsize=(10, 6.5 if eef is not None else 4), layout="constrained")
    axes = fig.subplots(2 if eef is not None else 1, 1, sharex=True, squeeze=False)[:, 0]
    unit = "N" if channel.startswith("f") else "N m"

    ax = axes[0]
    ax.plot(
        ep.wrench_time,
        wrench_channel(ep.wrench[arm], channel),
        lw=0.6,
        color="C0",
        alpha=0.45,
        label="measured (noisy)",
    )
    if arm in ep.wrench_clean:
        ax.plot(
            ep.wrench_time,
            wrench_channel(ep.wrench_clean[arm], channel),
            lw=1.2,
            color="C0",
            label="noise-free",
        )
    draw_events(ax, picked, label=True)
    ax.set_ylabel(f"{arm} {channel} [{unit}]")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)

    if eef is not None:
        ax = axes[1]
        obs_time = ep.obs.get("time", np.arange(ep.num_steps, dtype=float))
        ax.plot(obs_time, eef[:, EEF_Z_COLUMN[arm]], color="C1", lw=1.2)
        draw_events(ax, picked, label=False)
        ax.set_ylabel(f"{arm} eef height z [m]")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"{ep.task} | {name} | {ep.instruction}", fontsize=10)

    out = Path(out) if out is not None else path.with_name(f"{path.stem}_{name}_{channel}.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return out
