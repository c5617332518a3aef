"""Wrist force/torque recording at a fixed rate inside the physics substeps, with a sensor-noise model.

MuJoCo's force/torque sensors are noise-free. A real wrist F/T sensor is not: each reading carries
white noise, and its zero offset (bias) drifts slowly with temperature and cable strain. We model
per axis: reading = clean + bias(t) + white, where bias is an Ornstein-Uhlenbeck process (stationary
std `*_bias_std`, time constant `bias_tau_s`) started from its stationary distribution. The paper's
EMA smoothing and quantile normalisation exist for exactly this kind of stream.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from fmvla.shapes import ARMS
from fmvla.utils import dataclass_from_dict


@dataclass(frozen=True)
class WrenchNoise:
    force_white_std: float = 0.15  # N, per sample
    torque_white_std: float = 0.004  # N m, per sample
    force_bias_std: float = 0.6  # N, stationary std of the drifting offset
    torque_bias_std: float = 0.015  # N m
    bias_tau_s: float = 30.0  # s, correlation time of the drift

    @classmethod
    def from_dict(cls, cfg: dict | None) -> WrenchNoise:
        noise = dataclass_from_dict(cls, {k: float(v) for k, v in (cfg or {}).items()}, "wrench_noise")
        if min(asdict(noise).values()) < 0 or noise.bias_tau_s == 0:
            raise ValueError(f"wrench_noise: stds must be >= 0 and bias_tau_s > 0, got {asdict(noise)}")
        return noise

    def white_std(self) -> np.ndarray:
        return np.array([self.force_white_std] * 3 + [self.torque_white_std] * 3)

    def bias_std(self) -> np.ndarray:
        return np.array([self.force_bias_std] * 3 + [self.torque_bias_std] * 3)


class WrenchRecorder:
    """Holds the episode's wrench streams of both wrists, appended one sample at a time.

    With gravity compensation the env passes the reading the hand's own weight causes at each sample;
    it is subtracted (a tared sensor) and kept, so the uncompensated stream can be rebuilt exactly."""

    def __init__(self, capacity: int, rate_hz: float, noise: WrenchNoise):
        self.rate_hz = float(rate_hz)
        self.noise = noise
        self._capacity = int(capacity)
        self.reset(np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self.count = 0
        self._clean = {arm: np.zeros((self._capacity, 6), np.float32) for arm in ARMS}
        self._noisy = {arm: np.zeros((self._capacity, 6), np.float32) for arm in ARMS}
        self._tool = {arm: np.zeros((self._capacity, 6), np.float32) for arm in ARMS}
        self._bias = {arm: rng.standard_normal(6) * self.noise.bias_std() for arm in ARMS}
        dt = 1.0 / self.rate_hz
        self._decay = np.exp(-dt / self.noise.bias_tau_s)
        self._drift_std = np.sqrt(1.0 - self._decay**2) * self.noise.bias_std()

    def append(self, readings: dict[str, np.ndarray], tool: dict[str, np.ndarray] | None = None) -> None:
        """One sample per wrist; `tool`: the hand's weight in each reading, tared (None: no compensation)."""
        if self.count == self._capacity:  # grow rather than fail: a long manual rollout is legitimate
            for store in (self._clean, self._noisy, self._tool):
                for arm in ARMS:
                    store[arm] = np.concatenate([store[arm], np.zeros_like(store[arm])])
            self._capacity *= 2
        k = self.count
        for arm in ARMS:
            clean = readings[arm] if tool is None else readings[arm] - tool[arm]
            if tool is not None:
                self._tool[arm][k] = tool[arm]
            bias = self._bias[arm]
            self._clean[arm][k] = clean
            self._noisy[arm][k] = clean + bias + self._rng.standard_normal(6) * self.noise.white_std()
            self._bias[arm] = bias * self._decay + self._rng.standard_normal(6) * self._drift_std
        self.count += 1

    def history(self, arm: str, clean: bool = False, with_tool: bool = False) -> np.ndarray:
        """Samples 0..count-1 of one wrist, (count, 6) float32 (a view: copy before keeping it).
        `with_tool`: the tared hand weight added back (a new array)."""
        stream = (self._clean if clean else self._noisy)[arm][: self.count]
        return stream + self._tool[arm][: self.count] if with_tool else stream

    def times(self) -> np.ndarray:
        return np.arange(self.count, dtype=np.float64) / self.rate_hz
