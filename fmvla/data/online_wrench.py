"""Online (push-based) version of the wrench pipeline: raw 100 Hz samples in, processed 30 Hz frames out.

The concatenation of every `push` output equals the batch
`normalizer.normalize(ema(resample_causal(all_samples, in_rate, out_rate, num_taps), ema_alpha))`
on the whole stream so far, restricted to the frames that are *final*: frames that no later sample can change.

Frame j interpolates filtered samples lo = floor(j * in / out) and lo + 1 with weight frac. The batch function
clamps hi = lo + 1 to the last sample, so its last frame is final only if lo + 1 already exists or frac == 0.
For an included frame a clamped hi implies frac <= 1e-9 * in / out (the inclusion rule's tolerance); with
100 -> 30 Hz the output times of frames with lo = N - 1 land exactly on samples (frac == 0 bit-exactly), so
every frame the batch function returns is final and the online output equals it in full. For other rates a
frame whose clamped neighbour carries a (rounding-sized) nonzero weight is held back until lo + 1 arrives.

State is O(num_taps): the last num_taps - 1 raw samples, the last filtered samples that pending frames need
(at most a few), the EMA accumulator and the next frame index.
"""

from __future__ import annotations

import numpy as np

from fmvla.data.wrench_pipeline import QuantileNormalizer, lowpass_taps


class OnlineWrenchProcessor:
    def __init__(self, in_rate: float = 100.0, out_rate: float = 30.0, ema_alpha: float = 0.3,
                 normalizer: QuantileNormalizer | None = None, num_taps: int = 21):
        if not 0.0 < ema_alpha <= 1.0:
            raise ValueError(f"ema alpha must be in (0, 1], got {ema_alpha}")
        if in_rate <= 0 or out_rate <= 0:
            raise ValueError(f"rates must be positive, got in_rate={in_rate}, out_rate={out_rate}")
        self.in_rate, self.out_rate, self.ema_alpha = in_rate, out_rate, ema_alpha
        self.normalizer = normalizer
        self.taps = lowpass_taps(in_rate, 0.4 * out_rate, num_taps)  # the same filter resample_causal builds
        self.reset()

    def reset(self) -> None:
        self._raw_tail: np.ndarray | None = None  # last num_taps - 1 raw samples (x[0]-padded at the start)
        self._filt = np.empty((0, 0))  # filtered samples with indices _filt_base .. num_samples - 1
        self._filt_base = 0
        self._ema: np.ndarray | None = None
        self._num_samples = 0
        self._next_frame = 0

    @property
    def num_samples(self) -> int:
        return self._num_samples

    @property
    def num_frames(self) -> int:
        """Frames emitted so far."""
        return self._next_frame

    # ------------------------------------------------------------------ steps
    def _check(self, samples) -> np.ndarray:
        x = np.asarray(samples, dtype=np.float64)
        if x.ndim != 2:
            raise ValueError(f"samples must be (n, C), got shape {x.shape}")
        if self._raw_tail is not None and x.shape[1] != self._raw_tail.shape[1]:
            raise ValueError(f"samples have {x.shape[1]} channels, the stream has {self._raw_tail.shape[1]}")
        bad = ~np.isfinite(x).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"sample {i} of this push (stream sample index {self._num_samples + i}) is NaN or inf")
        return x

    def _filter(self, x: np.ndarray) -> np.ndarray:
        """Causal FIR of the new samples, continuing the stream (the same np.convolve as causal_fir)."""
        if self._raw_tail is None:  # causal_fir pads the start with x[0]
            self._raw_tail = np.repeat(x[:1], len(self.taps) - 1, axis=0)
            self._filt = np.empty((0, x.shape[1]))
        padded = np.concatenate([self._raw_tail, x], axis=0)
        out = np.empty_like(x)
        for c in range(x.shape[1]):
            out[:, c] = np.convolve(padded[:, c], self.taps, mode="valid")
        self._raw_tail = padded[len(padded) - (len(self.taps) - 1):]
        return out

    def _frame_grid(self, j: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """lo, hi (clamped to n - 1) and frac of frames j, computed exactly as resample_causal does."""
        pos = j * self.in_rate / self.out_rate
        lo = np.floor(pos + 1e-9).astype(int)
        return lo, np.minimum(lo + 1, n - 1), pos - lo

    def _final_frames(self) -> np.ndarray:
        """Indices of the pending frames that the batch function includes and no later sample changes."""
        n = self._num_samples
        n_out = int(np.floor((n - 1) * self.out_rate / self.in_rate + 1e-9)) + 1
        j = np.arange(self._next_frame, n_out)
        lo, _, frac = self._frame_grid(j, n)
        final = (lo + 1 <= n - 1) | (frac == 0.0)
        stop = int(np.argmin(final)) if not final.all() else len(j)  # emit in order: EMA is sequential
        return j[:stop]

    def _resample(self, j: np.ndarray) -> np.ndarray:
        lo, hi, frac = self._frame_grid(j, self._num_samples)
        f = self._filt
        return f[lo - self._filt_base] * (1 - frac[:, None]) + f[hi - self._filt_base] * frac[:, None]

    def _smooth(self, frames: np.ndarray) -> np.ndarray:
        """ema() continued across pushes, operation for operation (y[0] = x[0] enters as the accumulator)."""
        out = np.empty_like(frames)
        a = self.ema_alpha
        for t in range(frames.shape[0]):
            acc = frames[t] if self._ema is None else self._ema
            self._ema = a * frames[t] + (1 - a) * acc
            out[t] = self._ema
        return out

    def _trim(self) -> None:
        """Keep only the filtered samples that the next pending frame can still read."""
        lo_next = int(self._frame_grid(np.array([self._next_frame]), self._num_samples)[0][0])
        keep_from = min(lo_next, self._num_samples)
        self._filt = self._filt[keep_from - self._filt_base:].copy()
        self._filt_base = keep_from

    # ------------------------------------------------------------------ public
    def push(self, samples) -> np.ndarray:
        """Raw (n, C) samples at in_rate -> the newly final processed frames (m, C), m possibly 0."""
        x = self._check(samples)
        if x.shape[0] == 0:
            channels = x.shape[1] if self._raw_tail is None else self._raw_tail.shape[1]
            return np.empty((0, channels))
        filtered = self._filter(x)  # first: it sets up the per-stream state on the first push
        self._filt = np.concatenate([self._filt, filtered], axis=0)
        self._num_samples += x.shape[0]
        j = self._final_frames()
        frames = self._smooth(self._resample(j)) if len(j) else np.empty((0, x.shape[1]))
        self._next_frame += len(j)
        self._trim()
        return frames if self.normalizer is None else self.normalizer.normalize(frames)
