"""Wrench history processing of the paper's appendix, causal end to end.

raw 100 Hz stream -> anti-aliased resample to 30 Hz -> first-order EMA (alpha 0.3) -> quantile
normalisation to [-1, 1] from the training split's q01/q99 -> (training only) a random-length
Gaussian noise prefix, so the history's length cannot leak episode progress.

Every step is causal: frame j (at t = j / out_rate) depends only on samples up to that time, so a
robot that processes its stream online gets exactly the frames training saw.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from fmvla.utils import dataclass_from_dict


def lowpass_taps(in_rate: float, cutoff_hz: float, num_taps: int = 21) -> np.ndarray:
    """A Hamming-windowed sinc low-pass FIR (unit DC gain), applied causally before decimation."""
    n = np.arange(num_taps) - (num_taps - 1) / 2
    taps = np.sinc(2 * cutoff_hz / in_rate * n) * np.hamming(num_taps)
    return taps / taps.sum()


def causal_fir(x: np.ndarray, taps: np.ndarray) -> np.ndarray:
    """y[k] = sum_i taps[i] x[k - i]; the first samples are padded with x[0] (no start-up transient)."""
    x = np.asarray(x, dtype=np.float64)
    padded = np.concatenate([np.repeat(x[:1], len(taps) - 1, axis=0), x], axis=0)
    out = np.empty_like(x)
    for c in range(x.shape[1]):
        out[:, c] = np.convolve(padded[:, c], taps, mode="valid")
    return out


def resample_causal(x: np.ndarray, in_rate: float = 100.0, out_rate: float = 30.0,
                    num_taps: int = 21) -> np.ndarray:
    """(N, C) at in_rate -> (M, C) at out_rate, M = floor((N - 1) * out_rate / in_rate) + 1.

    Low-pass below 0.4 x out_rate (anti-aliasing), then linear interpolation at the output times,
    using only samples at or before each output time."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"wrench history must be (N, C) with N >= 1, got shape {x.shape}")
    filtered = causal_fir(x, lowpass_taps(in_rate, 0.4 * out_rate, num_taps))
    n_out = int(np.floor((x.shape[0] - 1) * out_rate / in_rate + 1e-9)) + 1
    pos = np.arange(n_out) * in_rate / out_rate  # fractional input index of each output frame
    lo = np.floor(pos + 1e-9).astype(int)
    hi = np.minimum(lo + 1, x.shape[0] - 1)
    frac = (pos - lo)[:, None]
    return filtered[lo] * (1 - frac) + filtered[hi] * frac


def ema(x: np.ndarray, alpha: float = 0.3) -> np.ndarray:
    """Causal first-order EMA: y[0] = x[0], y[t] = alpha x[t] + (1 - alpha) y[t - 1]."""
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"ema alpha must be in (0, 1], got {alpha}")
    x = np.asarray(x, dtype=np.float64)
    out = np.empty_like(x)
    acc = x[0]
    for t in range(x.shape[0]):
        acc = alpha * x[t] + (1 - alpha) * acc
        out[t] = acc
    return out


@dataclass
class QuantileNormalizer:
    """Maps q01 -> -1 and q99 -> +1 per channel, linearly and unclipped: contact peaks beyond the 99th
    percentile are exactly the events the memory must keep, so they may exceed 1.

    `soft_clip` c (wrench histories only; None: off, the paper's) then bounds the result smoothly,
    c * tanh(y / c): [-1, 1] is nearly unchanged, a peak still stands out but stays below c. Without it the
    cups' rare impact spikes (up to ~46 in normalised units) hold most of a history's squared energy and
    so most of Stage 1's reconstruction loss (experiments/README.md, session 47)."""

    q01: np.ndarray
    q99: np.ndarray
    soft_clip: float | None = None

    def __post_init__(self):
        if self.soft_clip is not None and not float(self.soft_clip) > 0:
            raise ValueError(f"soft_clip must be > 0 or None, got {self.soft_clip!r}")

    @classmethod
    def fit(cls, data: np.ndarray, low: float = 0.01, high: float = 0.99,
            soft_clip: float | None = None) -> QuantileNormalizer:
        data = np.asarray(data, dtype=np.float64)
        if not np.isfinite(data).all():
            raise ValueError("quantile statistics: data contains NaN or inf")
        return cls(np.quantile(data, low, axis=0), np.quantile(data, high, axis=0), soft_clip)

    # A channel whose 1%-99% range is (almost) empty, e.g. an idle arm's actions (0 up to rare 1e-6
    # corrections), gets this range around its centre: with the bare range a 1e-6 deviation became
    # a normalised value of 100 and dominated the Stage-2 loss.
    MIN_RANGE = 1e-3

    def _scale(self) -> np.ndarray:
        return np.maximum(self.q99 - self.q01, self.MIN_RANGE)

    def _centre(self) -> np.ndarray:
        return (np.asarray(self.q01) + np.asarray(self.q99)) / 2.0

    def normalize(self, x: np.ndarray) -> np.ndarray:
        y = 2.0 * (np.asarray(x) - self._centre()) / self._scale()
        if self.soft_clip is None:
            return y
        c = float(self.soft_clip)
        return c * np.tanh(y / c)

    def denormalize(self, y: np.ndarray) -> np.ndarray:
        y = np.asarray(y)
        if self.soft_clip is not None:  # values at the bound map to the largest finite input
            c = float(self.soft_clip)
            y = c * np.arctanh(np.clip(y / c, -1.0 + 1e-12, 1.0 - 1e-12))
        return y / 2.0 * self._scale() + self._centre()

    def state_dict(self) -> dict:
        state = {"q01": np.asarray(self.q01).tolist(), "q99": np.asarray(self.q99).tolist()}
        if self.soft_clip is not None:  # absent when off: as the checkpoints from before the option
            state["soft_clip"] = float(self.soft_clip)
        return state

    @classmethod
    def from_state_dict(cls, state: dict) -> QuantileNormalizer:
        return cls(np.asarray(state["q01"], dtype=np.float64), np.asarray(state["q99"], dtype=np.float64),
                   state.get("soft_clip"))


def noise_prepad(x: np.ndarray, rng: np.random.Generator, max_len: int = 1000, sigma: float = 0.05) -> np.ndarray:
    """Prefix a normalised history with 0..max_len frames of N(0, sigma^2) noise (training only)."""
    n = int(rng.integers(0, max_len + 1))
    return np.concatenate([rng.normal(0.0, sigma, size=(n, x.shape[1])), x], axis=0)


def process_stream(x: np.ndarray, in_rate: float, out_rate: float = 30.0, alpha: float = 0.3) -> np.ndarray:
    """(N, C) raw -> processed frames at out_rate (causal resample, then causal EMA), not yet normalised:
    the one chain Stage 1, Stage 2 and the frozen encoder all apply (online: fmvla.data.online_wrench)."""
    return ema(resample_causal(x, in_rate, out_rate), alpha)


STREAMS = ("wrench", "joint_state")


@dataclass(frozen=True)
class HistoryPipeline(Mapping):
    """How a raw stream becomes a Stage-1 encoder's input: the contract between Stage 1 and Stage 2.

    Stage 1 writes it into its checkpoint (`to_dict`); a Stage-2 run that freezes that encoder derives
    its histories from it (rate, EMA, arm, pre-pad: fmvla.lit.vla_datamodule.vae_window) and the online
    policy processes its stream the same way. It reads as a mapping too (`pipeline["rate"]`), as the
    stored dict does. Checkpoints from before the pre-pad was recorded have none (None)."""

    stream: str  # "wrench" (one arm's F/T) or "joint_state"
    arm: str  # the wrench arm ("right"); joint_state reads both arms
    in_rate: float  # Hz of the raw stream (100 wrench, 20 joint state)
    rate: float  # Hz of the processed frames
    ema_alpha: float
    channels: int
    normalizer: dict  # QuantileNormalizer state of the training split (pooled over its tasks)
    task_normalizers: dict | None = None  # per task, when Stage 1 normalised per task
    prepad_max_frames: int | None = None  # Stage 1's training pre-pad
    prepad_sigma: float | None = None
    tasks: tuple = ()
    files: tuple = ()

    def __post_init__(self):
        if self.stream not in STREAMS:
            raise ValueError(f"pipeline.stream must be one of {STREAMS}, got {self.stream!r}")
        for name in ("in_rate", "rate"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"pipeline.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 < float(self.ema_alpha) <= 1:
            raise ValueError(f"pipeline.ema_alpha must be in (0, 1], got {self.ema_alpha!r}")

    @classmethod
    def from_dict(cls, d: Mapping, where: str = "pipeline") -> HistoryPipeline:
        if isinstance(d, HistoryPipeline):
            return d
        return dataclass_from_dict(cls, d, where)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["tasks"], d["files"] = list(self.tasks), list(self.files)
        # absent, not None: as the checkpoints before these keys existed
        return {k: v for k, v in d.items() if v is not None}

    def process(self, raw: np.ndarray) -> np.ndarray:
        """Raw stream at in_rate (N, C) -> processed frames at `rate` (T, C), not normalised."""
        return process_stream(raw, self.in_rate, self.rate, self.ema_alpha)

    # a read-only mapping over to_dict()
    def __getitem__(self, key: str):
        return self.to_dict()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.to_dict())

    def __len__(self) -> int:
        return len(self.to_dict())
