"""Scripted expert for the buttons task: close the right gripper, press N times, open, stay still.

Between presses the hand returns to one hover pose that is fixed for the episode, so the scene at the
hover looks the same after 0, 1 or 2 presses. Timing is randomised per episode and per press (start
delay, hover dwell, descent speed, press depth beyond the click, hold at the bottom), so that neither
the episode length nor the elapsed time gives the count away.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from fmvla.tasks.expert_base import GRIP_CLOSE, GRIP_OPEN, HandTarget, PhaseExpert, bimanual_action, hand_pos
from fmvla.utils import dataclass_from_dict


@dataclass(frozen=True)
class ButtonsExpertConfig:
    start_delay_s: tuple[float, float] = (0.2, 4.0)
    # m of the grip site above the cap's top, one draw per episode; the closed fingertips reach ~5.5 mm below
    # the grip site, so they hover 2.5-5.5 mm above the cap and a press moves the hand ~1.5-2 cm
    hover_height: tuple[float, float] = (0.008, 0.011)
    hover_dwell_s: tuple[float, float] = (0.3, 3.0)  # each time at the hover
    descent_speed: tuple[float, float] = (0.05, 0.12)  # m/s, one draw per press
    extra_depth: tuple[float, float] = (0.002, 0.005)  # m past the click depth, one draw per press
    hold_s: tuple[float, float] = (0.05, 0.3)
    push_ramp: tuple[float, float] = (0.002, 0.004)  # m of extra OSC goal lead per step while pressing
    transit_speed: float = 0.25  # m/s
    # chance, per press, that a tap short of the click comes first (then back to the hover, a dwell, and the press):
    # demos in which a contact that did not click is followed by another press (0: none, the paper's expert)
    tap_share: float = 0.0
    tap_depth: tuple[float, float] = (0.0015, 0.003)  # m of cap travel of such a tap, below the click depth
    tap_descent_speed: tuple[float, float] = (0.04, 0.06)  # m/s: slow, since a fast descent overshoots by mm
    presses: int | None = None  # None: the instruction's N (tests override it: overcount, soft taps)
    press_depth: float | None = None  # m; None: click depth + extra_depth (tests: a soft tap)

    @classmethod
    def from_dict(cls, cfg: dict | None) -> ButtonsExpertConfig:
        out = dataclass_from_dict(cls, cfg, "expert")
        if not 0.0 <= out.tap_share <= 1.0:
            raise ValueError(f"expert.tap_share: a chance per press in [0, 1], got {out.tap_share}")
        if not 0.0 < out.tap_depth[0] <= out.tap_depth[1]:
            raise ValueError(f"expert.tap_depth: need 0 < low <= high (m), got {list(out.tap_depth)}")
        return out


class ButtonsExpert(PhaseExpert):
    def __init__(self, env, rng: np.random.Generator, config: ButtonsExpertConfig | dict | None = None):
        self.cfg = config if isinstance(config, ButtonsExpertConfig) else ButtonsExpertConfig.from_dict(config)
        super().__init__(env, rng)

    def describe(self) -> dict:
        return {"expert": "buttons", **asdict(self.cfg), "hover": self.hover.tolist(), "presses": self.presses}

    def build_plan(self, target: int):
        env, cfg, u = self.env, self.cfg, self.rng.uniform
        self.presses = target if cfg.presses is None else int(cfg.presses)
        cap_top = env.cap_top().astype(float)
        self.hover = cap_top + (0.0, 0.0, u(*cfg.hover_height))
        self.grip = GRIP_OPEN
        self.hold_target = hand_pos(env, "right")
        plan = [("start", self._wait(self.seconds(*cfg.start_delay_s))), ("close", self._close()),
                ("to_hover", self._goto(self.hover))]
        if cfg.tap_share and cfg.tap_depth[1] >= env.click_depth:
            raise ValueError(f"expert.tap_depth: a tap must stay below the click depth {env.click_depth} m, "
                             f"got up to {cfg.tap_depth[1]}")
        for i in range(self.presses):
            depth = cfg.press_depth if cfg.press_depth is not None else env.click_depth + u(*cfg.extra_depth)
            if cfg.tap_share and self.rng.random() < cfg.tap_share:  # no draw at 0: the paper's demos unchanged
                plan += [
                    (f"tap_dwell_{i}", self._wait(self.seconds(*cfg.hover_dwell_s))),
                    (f"tap_{i}", self._press(u(*cfg.tap_depth), u(*cfg.tap_descent_speed), cfg.push_ramp[0],
                                             self.seconds(*cfg.hold_s))),
                    (f"tap_lift_{i}", self._goto(self.hover)),
                ]
            plan += [
                (f"dwell_{i}", self._wait(self.seconds(*cfg.hover_dwell_s))),
                (f"press_{i}", self._press(depth, u(*cfg.descent_speed), u(*cfg.push_ramp), self.seconds(*cfg.hold_s))),
                (f"lift_{i}", self._goto(self.hover)),
            ]
        plan += [("dwell_end", self._wait(self.seconds(*cfg.hover_dwell_s))), ("open", self._open())]
        return plan

    # ------------------------------------------------------------------ phases
    def _action(self, target: HandTarget, push: float = 0.0):
        return bimanual_action(self.env, target, self.left_idle(), push)

    def _hand(self, pos, max_speed: float = 0.25) -> HandTarget:
        """The right hand's target: a press only needs the fingertips down, so the hand keeps the
        orientation it started with (no turn to a canonical pose)."""
        return HandTarget(pos, self.start_rot["right"], self.grip, max_speed)

    def hold_action(self):
        return self._action(self._hand(self.hold_target))

    def _wait(self, steps: int):
        def phase(k):
            return self.hold_action() if k < steps else None
        return phase

    def _close(self):
        def phase(k):
            if k > 4 and (self.env.gripper_openings()[0] < 0.15 or k > 30):
                return None
            self.grip = GRIP_CLOSE
            return self.hold_action()
        return phase

    def _open(self):
        def phase(k):
            if k > 4 and (self.env.gripper_openings()[0] > 0.95 or k > 30):
                return None
            self.grip = GRIP_OPEN
            return self.hold_action()
        return phase

    def _goto(self, goal: np.ndarray, tol: float = 0.002, timeout_s: float = 6.0):
        def phase(k):
            self.hold_target = goal
            pos = hand_pos(self.env, "right")
            if (np.linalg.norm(pos - goal) < tol and k > 2) or k > timeout_s * self.env.control_freq:
                return None
            return self._action(self._hand(goal, max_speed=self.cfg.transit_speed))
        return phase

    def _press(self, depth: float, speed: float, ramp: float, hold_steps: int):
        """Descend at `speed`; once the cap is touched, lead the OSC goal further each step (building force
        like a person pushing harder) until the cap reaches `depth`, then hold that lead for `hold_steps`."""
        # OSC tracks a goal `lead` ahead with a ~0.15 s time constant: this lead gives about `speed` in free air.
        state = {"lead": speed * 0.15, "held": None, "hold_z": None}

        def phase(k):
            env = self.env
            if state["held"] is None and env.button_depth() >= depth:
                state["held"] = 0
                state["hold_z"] = hand_pos(env, "right")[2]  # hold here: no deeper than asked (soft taps stay soft)
            if state["held"] is not None:
                state["held"] += 1
                if state["held"] > hold_steps:
                    self.hold_target = hand_pos(env, "right")
                    return None
            elif env.button_depth() > 0.0005:
                state["lead"] = min(state["lead"] + ramp, 0.05)
            if k > 8 * env.control_freq:
                return None
            pos = hand_pos(env, "right")
            z = state["hold_z"] if state["held"] is not None else pos[2] - state["lead"]
            goal = np.array([self.hover[0], self.hover[1], z])
            return self._action(self._hand(goal, max_speed=1.0))
        return phase
