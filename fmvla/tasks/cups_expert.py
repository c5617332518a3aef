"""Scripted expert for the cups task: inspect the cups front to back, pick the block with the left hand.

The right arm hovers above the front cup (a pose fixed for the episode), grasps the cup's knob, lifts
the cup and carries it aside. If the block is under it (the expert knows the target: privileged), the
left arm picks the block up and holds it out of the way, and the right arm puts the cup back. Otherwise
the cup goes back exactly where it was (closed loop on the cup's position), the right hand returns to
the SAME hover pose, and the back cup is inspected the same way. At the end the right gripper is open
and both arms hold still, the left hand holding the block.

Timing and motion are randomised per episode (start delay, dwells, speeds, heights), so that neither the
elapsed time nor the motion at the hover tells whether the front cup was already inspected.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from fmvla.tasks.base import TABLE_TOP_Z
from fmvla.tasks.cups import BLOCK_HALF, KNOB_CENTER
from fmvla.tasks.expert_base import DOWN, GRIP_CLOSE, GRIP_OPEN, HandTarget, PhaseExpert, bimanual_action, hand_pos
from fmvla.utils import dataclass_from_dict

# Both grippers point down. The Panda hand is ~20 cm long along its finger axis and ~6 cm thin across it:
# the left fingers close along world y (thin along x: it fits between the two cups), the right fingers
# along world x (thin along y: the hands can work side by side while the right one holds a cup aside).
FINGERS_Y = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FINGERS_X = DOWN
OSC_TAU = 0.15  # s: OSC follows a goal `lead` ahead at about lead / OSC_TAU ("achieved" goal mode)
KNOB_GRIP = KNOB_CENTER + 0.003  # grip site above the rim: pads on the knob, fingertips clear of the cup top
BLOCK_GRIP = BLOCK_HALF + 0.004  # grip site above the table: fingertips clear of the table
SLOW_ZONE = 0.025  # m before a grasp or a set-down where the hand slows to the approach speed
PRE_LAND = 0.005  # m above the table where a cup being set down is aligned with its spot


@dataclass(frozen=True)
class CupsExpertConfig:
    start_delay_s: tuple[float, float] = (0.2, 3.0)
    hover_height: tuple[float, float] = (0.05, 0.09)  # m of the hover above the grasp pose, one draw per episode
    hover_dwell_s: tuple[float, float] = (0.3, 2.0)  # each time at the front hover
    pause_back_s: tuple[float, float] = (0.1, 0.5)  # above the back cup before descending to it
    transit_speed: tuple[float, float] = (0.14, 0.2)  # m/s, one draw per episode
    carry_speed: tuple[float, float] = (0.1, 0.14)  # m/s while a cup is in the hand, one draw per episode
    approach_speed: tuple[float, float] = (0.04, 0.07)  # m/s for the last cm to a grasp or to the table
    lift_clearance: tuple[float, float] = (0.09, 0.12)  # m of the carried cup's rim above the table
    aside_dy: tuple[float, float] = (0.2, 0.24)  # m the lifted cup is carried towards -y
    block_lift: tuple[float, float] = (0.08, 0.12)  # m the left hand lifts the block
    left_retreat_dy: tuple[float, float] = (0.2, 0.24)  # m the block is then moved towards +y (clear of the cup)
    grip_settle_s: tuple[float, float] = (0.2, 0.4)  # wait after a grasp closes before lifting
    tol: float = 0.003  # m: a move is done this close to its goal
    reinspect_front: bool = False  # tests: after the front cup, lift it again (a re-inspection failure)
    grasp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, tests: grasp each knob this far off its centre

    @classmethod
    def from_dict(cls, cfg: dict | None) -> CupsExpertConfig:
        return dataclass_from_dict(cls, cfg, "expert")


def osc_max_speed(speed: float, control_freq: float) -> float:
    """HandTarget.max_speed (the per-step goal lead) that makes the OSC hand move at about `speed` m/s."""
    return speed * OSC_TAU * control_freq


class CupsExpert(PhaseExpert):
    def __init__(self, env, rng: np.random.Generator, config: CupsExpertConfig | dict | None = None):
        self.cfg = config if isinstance(config, CupsExpertConfig) else CupsExpertConfig.from_dict(config)
        super().__init__(env, rng)

    def describe(self) -> dict:
        return {"expert": "cups", **asdict(self.cfg), "drawn": dict(self.draws), "hover": self.hover.tolist()}

    # ------------------------------------------------------------------ plan
    def build_plan(self, target: int):
        env, cfg, u = self.env, self.cfg, self.rng.uniform
        self.draws = {k: float(u(*getattr(cfg, k))) for k in (
            "hover_height", "transit_speed", "carry_speed", "approach_speed", "lift_clearance", "aside_dy",
            "block_lift", "left_retreat_dy")}
        self.spots = [env.cup_pos(i) for i in range(2)]  # where each cup stands: it goes back exactly there
        self.hover = self._hover_over(0)
        self.right = HandTarget(hand_pos(env, "right"), FINGERS_X, GRIP_OPEN, self._speed("transit_speed"))
        self.left = HandTarget(self.left_home.copy(), FINGERS_Y, GRIP_OPEN, self._speed("transit_speed"))
        plan = [("start", self._wait(self.seconds(*cfg.start_delay_s))),
                ("to_hover", self._move_right(self.hover, "transit_speed")),
                ("dwell_0", self._wait(self.seconds(*cfg.hover_dwell_s)))]
        plan += self._lift_aside(0, "front")
        if target == 0:
            return plan + self._pick_block() + self._put_back(0, "front", self.hover)
        plan += self._put_back(0, "front", self.hover)
        plan += [("dwell_1", self._wait(self.seconds(*cfg.hover_dwell_s)))]
        if cfg.reinspect_front:
            return plan + self._lift_aside(0, "front_again")
        plan += [("to_back", self._move_right(self._hover_over(1), "transit_speed")),
                 ("pause_back", self._wait(self.seconds(*cfg.pause_back_s)))]
        return plan + self._lift_aside(1, "back") + self._pick_block() + self._put_back(1, "back",
                                                                                        self._hover_over(1))

    def _hover_over(self, i: int) -> np.ndarray:
        return self.spots[i] + (0.0, 0.0, KNOB_GRIP + self.draws["hover_height"])

    def _speed(self, key: str) -> float:
        return osc_max_speed(self.draws[key], self.env.control_freq)

    def _lift_aside(self, i: int, name: str) -> list:
        """Grasp cup i's knob from its hover, lift it and carry it aside (towards -y)."""
        lift = (0.0, 0.0, self.draws["lift_clearance"])
        aside = (0.0, -self.draws["aside_dy"], self.draws["lift_clearance"])
        return [
            (f"descend_{name}", self._move_right(lambda: self._knob(i), "transit_speed", SLOW_ZONE)),
            (f"grasp_{name}", self._grip("right", GRIP_CLOSE)),
            (f"lift_{name}", self._move_right(lambda: self._knob(i, self.spots[i]) + lift, "carry_speed")),
            (f"aside_{name}", self._move_right(lambda: self._knob(i, self.spots[i]) + aside, "carry_speed")),
        ]

    def _put_back(self, i: int, name: str, retreat: np.ndarray) -> list:
        """Carry cup i back over its spot, set it down there, let go and rise to `retreat`."""
        over = (0.0, 0.0, self.draws["lift_clearance"])
        return [
            (f"over_{name}", self._move_right(lambda: self._cup_to(i, self.spots[i] + over), "carry_speed")),
            (f"set_down_{name}", self._set_down(i)),
            (f"release_{name}", self._grip("right", GRIP_OPEN)),
            (f"rise_{name}", self._move_right(retreat, "transit_speed")),
        ]

    def _pick_block(self) -> list:
        """Left hand: above the (now uncovered) block, down, grasp, lift, move it out of the cup's way."""
        block = self.env.block_pos()  # privileged; it does not move before the left hand takes it
        grasp = np.array([block[0], block[1], TABLE_TOP_Z + BLOCK_GRIP])
        above = grasp + (0.0, 0.0, 0.08)
        lifted = grasp + (0.0, 0.0, self.draws["block_lift"])
        away = lifted + (0.0, self.draws["left_retreat_dy"], 0.0)
        return [
            ("left_to_block", self._move_left(above, "transit_speed")),
            ("left_descend", self._move_left(grasp, "transit_speed", SLOW_ZONE)),
            ("left_grasp", self._grip("left", GRIP_CLOSE)),
            ("left_lift", self._move_left(lifted, "carry_speed")),
            ("left_away", self._move_left(away, "carry_speed")),
        ]

    # ------------------------------------------------------------------ geometry
    def _knob(self, i: int, rim: np.ndarray | None = None) -> np.ndarray:
        """Right-hand grasp pose on cup i's knob (cup i standing at `rim`, default: where it is now)."""
        rim = self.env.cup_pos(i) if rim is None else rim
        return rim + (0.0, 0.0, KNOB_GRIP) + np.asarray(self.cfg.grasp_offset)

    def _cup_to(self, i: int, rim_goal: np.ndarray) -> np.ndarray:
        """Hand goal that brings cup i's rim centre to `rim_goal`: corrects any slip of the cup in the hand."""
        return hand_pos(self.env, "right") + rim_goal - self.env.cup_pos(i)

    # ------------------------------------------------------------------ phases
    def _action(self) -> np.ndarray:
        """Both hands towards their current targets (phases only change the targets)."""
        return bimanual_action(self.env, self.right, self.left)

    def hold_action(self):
        return self._action()

    def _wait(self, steps: int):
        def phase(k):
            return self._action() if k < steps else None
        return phase

    def _move(self, arm: str, goal: np.ndarray | Callable[[], np.ndarray], speed_key: str, slow_within: float = 0.0,
              timeout_s: float = 8.0):
        """Move one hand to `goal` (a callable is re-evaluated every step) at the episode's `speed_key` speed,
        slowing to the approach speed for the last `slow_within` m (gentle contact with cups and the block).

        Done within `tol`, or once the hand has stopped close to the goal: a carried load makes the OSC
        spring settle a few mm short (steady-state sag), which no amount of waiting removes."""
        state = {"last": None}

        def phase(k):
            target = self.right if arm == "right" else self.left
            target.pos = np.asarray(goal() if callable(goal) else goal, dtype=float)
            pos = hand_pos(self.env, arm)
            err = np.linalg.norm(pos - target.pos)
            target.max_speed = self._speed("approach_speed" if err < slow_within else speed_key)
            stopped = state["last"] is not None and np.linalg.norm(pos - state["last"]) < 2e-4
            state["last"] = pos
            done = k > 2 and (err < self.cfg.tol or (stopped and err < 3 * self.cfg.tol))
            return None if done or k > timeout_s * self.env.control_freq else self._action()
        return phase

    def _move_right(self, goal, speed_key: str, slow_within: float = 0.0):
        return self._move("right", goal, speed_key, slow_within)

    def _move_left(self, goal, speed_key: str, slow_within: float = 0.0):
        return self._move("left", goal, speed_key, slow_within)

    def _grip(self, arm: str, command: float):
        """Close or open one gripper; done once the fingers stopped moving, then a short settle."""
        state = {"last": None, "still": 0, "settle": self.seconds(*self.cfg.grip_settle_s)}
        index = 0 if arm == "right" else 1

        def phase(k):
            (self.right if arm == "right" else self.left).grip = command
            opening = self.env.gripper_openings()[index]
            moving = state["last"] is None or abs(opening - state["last"]) > 0.002
            state["last"] = opening
            state["still"] = 0 if moving else state["still"] + 1
            if (state["still"] >= 2 and k > 4) or k > 40:
                state["settle"] -= 1
                if state["settle"] < 0:
                    return None
            return self._action()
        return phase

    def _set_down(self, i: int, timeout_s: float = 6.0):
        """Lower cup i onto its spot (closed loop on the cup's position) until it stands on the table.

        The OSC lags sideways while descending, so the cup first stops `PRE_LAND` above the table until it is
        back over its spot (or a second passed), then lands (aimed 2 mm into the table: it lands and stops)."""
        state = {"aligned": False, "waited": 0}

        def phase(k):
            cup = self.env.cup_pos(i)
            height = cup[2] - self.spots[i][2]
            if not state["aligned"] and height < PRE_LAND + 0.002:
                state["waited"] += 1
                state["aligned"] = (np.linalg.norm(cup[:2] - self.spots[i][:2]) < 7e-4
                                    or state["waited"] > self.env.control_freq)
            self.right.pos = self._cup_to(i, self.spots[i] + (0.0, 0.0, -0.002 if state["aligned"] else PRE_LAND))
            self.right.max_speed = self._speed("approach_speed" if height < SLOW_ZONE else "carry_speed")
            landed = height < 0.001
            return None if (landed and k > 2) or k > timeout_s * self.env.control_freq else self._action()
        return phase
