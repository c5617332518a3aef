"""Task 2 of the paper: press a blue button exactly N times, then open the gripper.

The button's cap rides a spring-loaded slide joint. A press counts ("clicks") only when the cap
passes `click_depth`; the detector then waits until the cap rises above `rearm_depth` before it can
click again (hysteresis), so a soft tap or chatter at the bottom never counts twice. Depth and the
click counter are hidden internals: observations carry only the button's pose, which is the same
after every press, so only the wrench history tells how many presses were made.

The task is one-handed, as in the paper: a click counts when the right hand is on the cap. A click
made by anything else (the left arm) ends the episode as `wrong_hand`, and the episode can only
settle as finished after the right hand has pushed the cap (at least to the re-arm depth).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from robosuite.models.objects import MujocoXMLObject

from fmvla.tasks.base import TABLE_TOP_Z, BimanualWrenchEnv

ASSETS = Path(__file__).parent / "assets"
COUNT_WORDS = {1: "once", 2: "twice", 3: "three times"}
CAP_TOP_HEIGHT = 0.058  # m above the button base: the cap's top surface at rest
PRESS_STARTED = 0.001  # m of cap travel: a press is under way (and over once the cap is back above it)
# m of cap travel in and out of a push for counting short presses: the closed fingers at the hover hold the cap
# near PRESS_STARTED, and it rises slowly after a press, so a wide band keeps that chatter from counting
PUSH_IN, PUSH_OUT = 0.003, 0.002


def button_instruction(target: int) -> str:
    return f"Press the blue button {COUNT_WORDS[target]}."


class ButtonsEnv(BimanualWrenchEnv):
    task_name = "buttons"

    def __init__(
        self,
        *,
        targets: tuple[int, ...] | list[int] = (1, 2, 3),
        button_x_range: tuple[float, float] = (-0.05, 0.08),
        button_y_range: tuple[float, float] = (-0.32, -0.18),
        click_depth: float = 0.009,
        rearm_depth: float = 0.004,
        **kwargs,
    ):
        bad = [t for t in targets if t not in COUNT_WORDS]
        if bad:
            raise ValueError(f"targets: {bad} not supported; valid: {sorted(COUNT_WORDS)}")
        if not 0 < rearm_depth < click_depth < 0.016:
            raise ValueError(f"need 0 < rearm_depth < click_depth < 0.016 m, got {rearm_depth}, {click_depth}")
        self.targets = tuple(int(t) for t in targets)
        self.button_x_range = tuple(button_x_range)
        self.button_y_range = tuple(button_y_range)
        self.click_depth = float(click_depth)
        self.rearm_depth = float(rearm_depth)
        super().__init__(**kwargs)

    # ---------------------------------------------------------------- scene
    def _load_task_objects(self, arena):
        self.button = MujocoXMLObject(str(ASSETS / "button.xml"), name="button", joints=None, obj_type="all",
                                      duplicate_collision_geoms=True)
        return [self.button]

    def _setup_task_references(self):
        model = self.sim.model
        self._button_body = model.body_name2id(self.button.root_body)
        self._press_qpos = model.get_joint_qpos_addr(self.button.naming_prefix + "press")
        self._cap_geoms = self.named_geom_mask([self.button.naming_prefix + "cap"])
        # every geom of the right robot (arm links and gripper): what may press the cap
        right_root = model.body_name2id(self.robots[0].robot_model.root_body)
        self._right_geoms = model.body_rootid[model.geom_bodyid] == right_root

    def _sample_layout(self, rng):
        return {"button_pos": [float(rng.uniform(*self.button_x_range)), float(rng.uniform(*self.button_y_range)),
                               TABLE_TOP_Z]}

    def _apply_layout(self, layout):
        self.sim.model.body_pos[self._button_body] = layout["button_pos"]

    # ---------------------------------------------------------------- events
    def _reset_task(self):
        self.click_times: list[float] = []
        self.other_clicks = 0  # clicks without the right hand on the cap
        self._right_pressed = False  # the right hand has pushed the cap past the re-arm depth
        self._right_on_press = False  # the right hand touched the cap during the press now under way
        self._armed = True
        self.max_depth = 0.0
        self.short_presses = 0  # pushes past PUSH_IN that let the cap back up past PUSH_OUT without a click
        self._press_under_way = False
        self._press_clicked = False

    def button_depth(self) -> float:
        """How far the cap is pushed in (m). Hidden internal: never part of the observation."""
        return float(-self.sim.data.qpos[self._press_qpos])

    def cap_top(self) -> np.ndarray:
        """World position of the cap's top centre at rest (what an expert aims at)."""
        return self.sim.data.body_xpos[self._button_body] + (0.0, 0.0, CAP_TOP_HEIGHT)

    def _task_substep(self):
        depth = self.button_depth()
        self.max_depth = max(self.max_depth, depth)
        # Who presses is latched over the press (contacts lag a substep, and a light cap can part from a fast
        # fingertip at the very substep it clicks): a click counts if the right hand touched the cap since
        # it last rose to rest.
        if depth > PRESS_STARTED and not self._right_on_press:
            self._right_on_press = self._right_hand_on_cap()
        if depth > PUSH_IN:
            self._press_under_way = True
        if self._armed and depth >= self.click_depth:
            if self._right_on_press:
                self.click_times.append(self.episode_time)
            else:
                self.other_clicks += 1
            self._armed = False
            self._press_clicked = True
        elif not self._armed and depth <= self.rearm_depth:
            self._armed = True
        if depth <= PRESS_STARTED:
            self._right_on_press = False
        if depth <= PUSH_OUT:
            if self._press_under_way and not self._press_clicked:
                self.short_presses += 1
            self._press_under_way = self._press_clicked = False
        if not self._right_pressed and depth > self.rearm_depth:
            self._right_pressed = self._right_on_press

    def _right_hand_on_cap(self) -> bool:
        return self.geoms_touch(self._cap_geoms, self._right_geoms)

    def task_event_counts(self):
        return {"click": len(self.click_times)}

    def event_times(self) -> dict[str, list[float]]:
        return {"click": list(self.click_times)}

    def trial_counts(self):
        return {"short_presses": int(self.short_presses)}

    def visible_object_state(self):
        return np.concatenate([self.sim.data.body_xpos[self._button_body], self.sim.data.body_xquat[self._button_body]])

    @property
    def instruction(self):
        return button_instruction(self.target)

    # ---------------------------------------------------------------- outcome
    def failure_detail(self):
        # a timeout or undercount is either a policy that never pushed the cap or one that pushed it short of the
        # click: the wrench then shows a contact although nothing counted, which a force memory may read as a press
        if self.outcome is not None and self.outcome[0]:
            return None
        if self.max_depth <= PUSH_IN:  # resting the fingers on the cap moves it ~1 mm
            return "button never pressed"
        if self.short_presses:
            return "a press stopped short of the click"
        return None

    def _task_started(self):
        # Standing still with an open gripper only means "done" after the right hand has pressed.
        return self._right_pressed

    def _task_outcome(self, settled):
        clicks = len(self.click_times)
        if self.other_clicks:
            return False, False, "wrong_hand"
        if clicks > self.target:
            return False, False, "overcount"
        if settled:
            return (True, True, None) if clicks == self.target else (True, False, "undercount")
        return False, False, None
