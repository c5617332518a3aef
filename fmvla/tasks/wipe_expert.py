"""Scripted expert for the wipe task: grasp the sponge, wipe N rounds across the bowl, release it.

Each round starts from the same pose, the sponge pressed on the bowl's left rim zone, so the scene
looks the same at the start of every round. The hand follows the bowl's inner surface profile,
commanded slightly below it so the OSC keeps the sponge pressed on. Timing, stroke speed, pressing
depth and how far past the rim zone a stroke reaches are randomised.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from fmvla.tasks.expert_base import GRIP_CLOSE, GRIP_OPEN, HandTarget, PhaseExpert, bimanual_action, hand_pos
from fmvla.utils import dataclass_from_dict


@dataclass(frozen=True)
class WipeExpertConfig:
    start_delay_s: tuple[float, float] = (0.2, 3.0)
    dwell_s: tuple[float, float] = (0.3, 2.5)  # at the left rim zone before each round
    stroke_speed: tuple[float, float] = (0.05, 0.10)  # m/s, one draw per stroke
    stroke_reach: tuple[float, float] = (0.06, 0.07)  # m from the bowl centre where a stroke turns
    press: tuple[float, float] = (0.006, 0.012)  # m the hand is commanded below the surface
    grasp_height: tuple[float, float] = (0.016, 0.016)  # m of the grip site above the sponge's centre at the close
    transit_speed: float = 0.25
    rounds: int | None = None  # None: the instruction's N (tests: overcount)
    partial_last: bool = False  # tests: the last stroke turns back before the far rim zone
    lift_mid_stroke: bool = False  # tests: the first stroke lifts off in the middle of the bowl

    @classmethod
    def from_dict(cls, cfg: dict | None) -> WipeExpertConfig:
        return dataclass_from_dict(cls, cfg, "expert")


class WipeExpert(PhaseExpert):
    def __init__(self, env, rng: np.random.Generator, config: WipeExpertConfig | dict | None = None):
        self.cfg = config if isinstance(config, WipeExpertConfig) else WipeExpertConfig.from_dict(config)
        super().__init__(env, rng)

    def describe(self) -> dict:
        return {"expert": "wipe", **asdict(self.cfg), "rounds": self.rounds}

    def build_plan(self, target: int):
        env, cfg, u = self.env, self.cfg, self.rng.uniform
        self.rounds = target if cfg.rounds is None else int(cfg.rounds)
        self.grip = GRIP_OPEN
        self.hold_target = hand_pos(env, "right")
        self.press = u(*cfg.press)
        self.reach = u(*cfg.stroke_reach)
        # a fixed height draws nothing, so the demos of a seed stay the ones recorded before this option
        lo, hi = cfg.grasp_height
        self.grasp_height = lo if lo == hi else u(lo, hi)
        sponge = env.sponge_pos()
        above_sponge = sponge + (0.0, 0.0, 0.09)
        plan = [
            ("start", self._wait(self.seconds(*cfg.start_delay_s))),
            ("to_sponge", self._goto(above_sponge, tol=0.004)),
            # grasp the upper part: the sponge must stick out below the fingertips to wipe with it
            ("descend", self._goto(sponge + (0.0, 0.0, self.grasp_height), tol=0.003)),
            ("close", self._set_grip(GRIP_CLOSE)),
            ("lift", self._goto(sponge + (0.0, 0.0, 0.12), tol=0.01)),
            ("to_bowl", self._goto_on_bowl(self.reach, clearance=0.05, tol=0.006)),
            ("touch", self._goto_on_bowl(self.reach, clearance=-self.press, tol=0.004, timeout_s=3.0)),
        ]
        for i in range(self.rounds):
            last = i == self.rounds - 1
            turn = 0.03 if (last and cfg.partial_last) else self.reach
            plan += [
                (f"dwell_{i}", self._wait(self.seconds(*cfg.dwell_s))),
                (f"stroke_right_{i}", self._stroke(-turn, u(*cfg.stroke_speed), lift=cfg.lift_mid_stroke and i == 0)),
                (f"stroke_left_{i}", self._stroke(self.reach, u(*cfg.stroke_speed))),
            ]
        plan += [
            ("dwell_end", self._wait(self.seconds(*cfg.dwell_s))),
            ("to_centre", self._stroke(0.0, u(*cfg.stroke_speed))),
            ("release", self._set_grip(GRIP_OPEN)),
            ("retreat", self._goto_relative((0.0, 0.0, 0.06), tol=0.005)),
        ]
        return plan

    # ------------------------------------------------------------------ geometry
    def _grip_offset(self) -> float:
        """Height of the hand above the sponge's bottom face, as grasped."""
        return float(hand_pos(self.env, "right")[2] - (self.env.sponge_pos()[2] - self.env.SPONGE_HALF[2]))

    def _on_bowl(self, u: float, clearance: float) -> np.ndarray:
        env = self.env
        centre = env.bowl_center()
        # The sponge's flat bottom rests on the highest point of the surface under its footprint. The grip
        # offset is re-measured every step: pressing makes the sponge creep up between the fingers.
        footprint = float(np.hypot(abs(u) + env.SPONGE_HALF[1], env.SPONGE_HALF[0]))  # farthest bottom corner
        z = env.bowl_base_z() + env.bowl.surface_height(footprint) + self._grip_offset() + clearance
        return np.array([centre[0], centre[1] + u, z])

    # ------------------------------------------------------------------ phases
    def _action(self, target: HandTarget):
        return bimanual_action(self.env, target, self.left_idle())

    def hold_action(self):
        return self._action(HandTarget(self.hold_target, grip=self.grip))

    def _wait(self, steps: int):
        return lambda k: self.hold_action() if k < steps else None

    def _set_grip(self, grip: float):
        def phase(k):
            self.grip = grip
            return self.hold_action() if k < 14 else None
        return phase

    def _goto(self, goal, tol: float, timeout_s: float = 6.0):
        goal = np.asarray(goal, dtype=float)

        def phase(k):
            self.hold_target = goal
            if (np.linalg.norm(hand_pos(self.env, "right") - goal) < tol and k > 2) or k > timeout_s * self.env.control_freq:
                return None
            return self._action(HandTarget(goal, grip=self.grip, max_speed=self.cfg.transit_speed))
        return phase

    def _goto_relative(self, delta, tol: float):
        state = {}

        def phase(k):
            if k == 0:
                state["goal"] = hand_pos(self.env, "right") + np.asarray(delta)
            return self._goto(state["goal"], tol)(k)
        return phase

    def _goto_on_bowl(self, u: float, clearance: float, tol: float, timeout_s: float = 6.0):
        def phase(k):
            goal = self._on_bowl(u, clearance)
            self.hold_target = goal
            if (np.linalg.norm(hand_pos(self.env, "right") - goal) < tol and k > 2) or k > timeout_s * self.env.control_freq:
                return None
            return self._action(HandTarget(goal, grip=self.grip, max_speed=self.cfg.transit_speed))
        return phase

    def _stroke(self, u_end: float, speed: float, lift: bool = False):
        """Slide along the wipe axis to `u_end`, following the surface `press` below it."""
        state = {}

        def phase(k):
            env = self.env
            u_now = float(hand_pos(env, "right")[1] - env.bowl_center()[1])
            if k == 0:
                state["u"], state["arrived"] = u_now, 0
            remaining = u_end - state["u"]
            if abs(remaining) < 1e-9:
                state["arrived"] += 1  # the path is done: let the hand catch up (walls stop it a few mm short)
            if (state["arrived"] and abs(u_end - u_now) < 0.006) or state["arrived"] > 10 or k > 10 * env.control_freq:
                self.hold_target = self._on_bowl(u_end, -self.press)
                return None
            # Advance a virtual point along the path at `speed`, never more than 2 cm ahead of the hand;
            # the height follows the surface under the sponge where it is now, not where the point is
            # (a goal height taken ahead of a lagging hand would ram the sponge into the wall).
            step = float(np.clip(remaining, -speed / env.control_freq, speed / env.control_freq))
            state["u"] = float(np.clip(state["u"] + step, u_now - 0.02, u_now + 0.02))
            clearance = -self.press
            if lift and abs(state["u"]) < 0.02:
                clearance = 0.03  # tests: leave the surface mid-stroke
            goal = self._on_bowl(env.sponge_offset(), clearance)
            goal[1] = env.bowl_center()[1] + state["u"]
            self.hold_target = goal
            return self._action(HandTarget(goal, grip=self.grip, max_speed=1.0))
        return phase
