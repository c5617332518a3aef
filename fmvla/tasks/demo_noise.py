"""Noise injected into the expert's executed actions while the clean ones are recorded (DART).

A policy trained only on the expert's own states drifts off them and has never seen how to come back
(covariate shift). Perturbing what the robot executes, while the dataset keeps what the closed-loop
expert commanded from the perturbed state, puts recoveries into the demonstrations. The perturbation
is an Ornstein-Uhlenbeck process on the hands' position commands: temporally correlated, so the hand
really wanders (white noise at 20 Hz would be filtered out by the OSC), and mean-reverting, so it
stays bounded. It comes in bursts (a fraction `duty` of the time, `burst_s` long on average): between
them the expert gets back on its path and reaches the tolerances that end its phases, which a
perturbation that never stops would keep it from. `phases` limits the bursts to some of the expert's
phases (wipe: the reach, not the strokes, whose contact a burst breaks). Several processes may run at once
(`action_noise` a list of them, e.g. a weak one everywhere plus a strong one on the reaches); they are
independent and add up. Rotations and grippers are never perturbed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from fmvla.shapes import ACTION_POS_DIMS
from fmvla.utils import dataclass_from_dict


@dataclass(frozen=True)
class ActionNoiseConfig:
    std: float = 0.0  # stationary std of each position command, in action units (1 = POS_SCALE m per step)
    corr_s: float = 0.5  # correlation time of the perturbation
    duty: float = 1.0  # fraction of the time a burst is on
    burst_s: float = 1.0  # mean length of a burst (exponentially distributed)
    arms: tuple[str, ...] = ("right", "left")
    phases: tuple[str, ...] | None = None  # the expert phases a burst may run in (None: all)

    @classmethod
    def from_dict(cls, cfg: dict | None, where: str = "expert.action_noise") -> ActionNoiseConfig:
        out = dataclass_from_dict(cls, cfg, where)
        if out.std < 0 or out.corr_s <= 0 or out.burst_s <= 0 or not 0 < out.duty <= 1:
            raise ValueError(f"{where}: need std >= 0, corr_s > 0, burst_s > 0 and 0 < duty <= 1; got "
                             f"std={out.std}, corr_s={out.corr_s}, burst_s={out.burst_s}, duty={out.duty}")
        unknown = set(out.arms) - {"right", "left"}
        if unknown:
            raise ValueError(f"{where}.arms: unknown arms {sorted(unknown)}; valid: ['left', 'right']")
        return out

    def check_phases(self, known_phases, where: str = "expert.action_noise") -> None:
        """Refuse phase names the task's expert does not have (a typo would silently mean 'no noise');
        `known_phases`: every phase the expert can plan (PhaseExpert.possible_phases)."""
        unknown = set(self.phases or ()) - set(known_phases)
        if unknown:
            raise ValueError(f"{where}.phases: unknown phases {sorted(unknown)}; this expert's: "
                             f"{list(known_phases)}")


def noise_configs(cfg) -> tuple[ActionNoiseConfig, ...]:
    """`expert.action_noise` as a tuple of processes: one mapping, a list of them, or nothing."""
    if cfg is None or isinstance(cfg, Mapping):
        return (ActionNoiseConfig.from_dict(cfg),)
    if isinstance(cfg, str) or not isinstance(cfg, Sequence) or not cfg:
        raise ValueError(f"expert.action_noise must be a mapping of ActionNoiseConfig fields or a non-empty list "
                         f"of them, got {cfg!r}")
    return tuple(ActionNoiseConfig.from_dict(c, _where(i, len(cfg))) for i, c in enumerate(cfg))


def check_noise_phases(processes, known_phases) -> None:
    """`ActionNoiseConfig.check_phases` for each process, named as `noise_configs` names them."""
    for i, config in enumerate(processes):
        config.check_phases(known_phases, _where(i, len(processes)))


def _where(index: int, count: int) -> str:
    return f"expert.action_noise[{index}]" if count > 1 else "expert.action_noise"


def noise_rng(seed: int, process: int = 0) -> np.random.Generator:
    """A perturbation's own stream: the expert's draws stay those of the noise-free demo of a seed. Process
    0 keeps the stream a single process had, so a one-process dataset regenerates unchanged."""
    return np.random.default_rng([int(seed), 104729] + ([process] if process else []))


class ActionNoise:
    """Per episode: `executed(action)` is the action plus the perturbation's next value, clipped."""

    def __init__(self, config: ActionNoiseConfig, control_freq: float, rng: np.random.Generator):
        self.config = config
        self.rng = rng
        self.decay = math.exp(-1.0 / (config.corr_s * control_freq))
        self.dims = [ACTION_POS_DIMS[0 if arm == "right" else 1] for arm in config.arms]
        # a two-state Markov chain per control step: bursts end at rate 1/burst_s, start so that `duty` is on
        self.p_stop = min(1.0, 1.0 / (config.burst_s * control_freq))
        self.p_start = 1.0 if config.duty == 1 else min(1.0, self.p_stop * config.duty / (1 - config.duty))
        self.on = False
        self.state = np.zeros((len(self.dims), 3))

    def executed(self, action: np.ndarray, phase: str | None = None) -> np.ndarray:
        """`phase`: the expert phase that produced `action`; outside `config.phases` no burst runs."""
        cfg = self.config
        if cfg.std == 0:
            return action
        if cfg.phases is not None and phase not in cfg.phases:
            self.on = False
            return action
        if self.on and cfg.duty < 1 and self.rng.random() < self.p_stop:
            self.on = False
        elif not self.on and self.rng.random() < self.p_start:
            # each burst starts from the stationary distribution: no warm-up at a tiny perturbation
            self.on, self.state = True, cfg.std * self.rng.standard_normal(self.state.shape)
        if not self.on:
            return action
        self.state = self.decay * self.state + cfg.std * math.sqrt(1 - self.decay**2) * self.rng.standard_normal(
            self.state.shape)
        out = np.array(action, dtype=np.float32)
        for row, dims in zip(self.state, self.dims):
            out[dims] += row
        return np.clip(out, -1.0, 1.0)
