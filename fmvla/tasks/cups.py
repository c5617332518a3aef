"""Task 1 of the paper: find a block hidden under one of two cups and pick it up with the left hand.

Two identical opaque cups stand upside down on the table, one closer to the robot ("front", smaller x)
and one farther ("back"); a small block lies under exactly one of them (target 0 = front, 1 = back).
The right arm lifts the cups (front first), the left arm picks the block up, and the right arm puts the
last lifted cup back. A cup may be lifted only once: after the front cup was put back, the scene looks
as before the first lift, so only the history (the wrench of the lift's load) tells it was inspected.

Events are detected at every 2 ms substep from privileged state:
- lift: a cup's rim rises above `lift_height` (re-armed once it rests on the table again),
- grasp: the block is held by both left finger pads and lifted above `grasp_height` (counted once),
- return: a lifted cup comes to rest upright on the table in the right hand, which then lets it go.
Observations carry the two cups' poses and (observe_uncovered_block, on in conf/task/cups.yaml) the block's
pose only while no cup covers it (zeros while one does): what the cameras show, so a low-dimensional
policy sees the block once its cup is lifted, as an image policy does, and the block under a cup stays
hidden. Without it (data and checkpoints from before 2026-12-17) the block is never observed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from robosuite.models.objects import BoxObject, MujocoXMLObject

from fmvla.tasks.base import TABLE_TOP_Z, BimanualWrenchEnv

ASSETS = Path(__file__).parent / "assets"
INSTRUCTION = "Find the block under the cup and pick it up with left hand."
CUP_NAMES = ("front", "back")  # index = target value
CUP_RADIUS = 0.035  # m, outer
CUP_INNER_RADIUS = 0.030
KNOB_CENTER = 0.095  # m above the cup's rim: where the right gripper holds it
KNOB_WIDTH = 0.024  # m along world x, the axis the right fingers close on (cup.xml's knob is this square)
BLOCK_HALF = 0.0125  # m: a 2.5 cm cube
BLOCK_RGBA = (0.72, 0.52, 0.3, 1.0)  # wooden
REST_HEIGHT = 0.008  # m: a cup whose rim is this close to the table (and upright) rests on it
UPRIGHT_COS = np.cos(np.deg2rad(10.0))
TIPPED_COS = np.cos(np.deg2rad(45.0))
FALLEN_Z = TABLE_TOP_Z - 0.05  # below the table top: off the table
LET_GO_SUBSTEPS = 25  # 50 ms resting out of the right hand: a release (or a fall), not a contact flicker


class CupsEnv(BimanualWrenchEnv):
    task_name = "cups"
    targets = (0, 1)  # 0: the block is under the front cup, 1: under the back cup

    def __init__(
        self,
        *,
        front_x_range: tuple[float, float] = (-0.18, -0.13),
        spacing_range: tuple[float, float] = (0.12, 0.15),
        cup_y_range: tuple[float, float] = (-0.12, -0.03),
        block_offset: float = 0.004,
        lift_height: float = 0.03,
        grasp_height: float = 0.02,
        knob_length: float = KNOB_WIDTH,
        observe_uncovered_block: bool = False,
        **kwargs,
    ):
        if spacing_range[0] < 2 * CUP_RADIUS + 0.03:
            raise ValueError(f"spacing_range: cups need >= {2 * CUP_RADIUS + 0.03:.3f} m between centres, "
                             f"got {spacing_range}")
        if not 0 <= block_offset <= CUP_INNER_RADIUS - BLOCK_HALF * np.sqrt(2):
            raise ValueError(f"block_offset: the block must fit inside the cup, got {block_offset}")
        if not KNOB_WIDTH <= knob_length <= 2 * CUP_RADIUS:
            raise ValueError(f"knob_length: between the knob's width {KNOB_WIDTH} m and the cup's diameter "
                             f"{2 * CUP_RADIUS} m, got {knob_length}")
        if not REST_HEIGHT < lift_height:
            raise ValueError(f"lift_height must exceed the resting tolerance {REST_HEIGHT} m, got {lift_height}")
        self.front_x_range = tuple(front_x_range)
        self.spacing_range = tuple(spacing_range)
        self.cup_y_range = tuple(cup_y_range)
        self.block_offset = float(block_offset)
        self.lift_height = float(lift_height)
        self.grasp_height = float(grasp_height)
        # Along world y (the cups stand unrotated), across the fingers' closing axis: how far off in y a grasp
        # may close and still hold the knob. The default is the square knob of every set before 2026-12-24.
        self.knob_length = float(knob_length)
        # False: the cups' poses only (14 values; the data and checkpoints from before 2026-12-17)
        self.observe_uncovered_block = bool(observe_uncovered_block)
        super().__init__(**kwargs)

    # ---------------------------------------------------------------- scene
    def _load_task_objects(self, arena):
        self.cups = [MujocoXMLObject(str(ASSETS / "cup.xml"), name=f"cup_{name}", obj_type="all",
                                     duplicate_collision_geoms=True) for name in CUP_NAMES]
        for cup in self.cups:
            knobs = [g for g in cup.worldbody.iter("geom") if g.get("name") in (f"{cup.naming_prefix}knob",
                                                                              f"{cup.naming_prefix}knob_visual")]
            if len(knobs) != 2:
                raise RuntimeError(f"{ASSETS / 'cup.xml'}: expected a geom named 'knob' (and its visual copy)")
            for geom in knobs:
                half_x, _, half_z = geom.get("size").split()
                geom.set("size", f"{half_x} {self.knob_length / 2} {half_z}")
        self.block = BoxObject(name="block", size=[BLOCK_HALF] * 3, rgba=list(BLOCK_RGBA), density=600.0,
                               friction=(1.0, 0.005, 0.0001))
        return [*self.cups, self.block]

    def _setup_task_references(self):
        model = self.sim.model
        self._cup_bodies = [model.body_name2id(cup.root_body) for cup in self.cups]
        self._block_body = model.body_name2id(self.block.root_body)
        self._cup_geoms = [self.named_geom_mask(cup.contact_geoms) for cup in self.cups]
        self._block_geoms = self.named_geom_mask(self.block.contact_geoms)
        # The two finger pads of each gripper: a grasp is a contact of both with the object
        # (robosuite's _check_grasp rule, done on geom masks because it runs at every substep).
        self._pads = [tuple(self.named_geom_mask(robot.gripper["right"].important_geoms[side])
                            for side in ("left_fingerpad", "right_fingerpad")) for robot in self.robots]

    def _sample_layout(self, rng):
        u = rng.uniform
        front_x = u(*self.front_x_range)
        cups = [[front_x, u(*self.cup_y_range)], [front_x + u(*self.spacing_range), u(*self.cup_y_range)]]
        angle, radius = u(0, 2 * np.pi), self.block_offset * np.sqrt(u())  # uniform in a small disc
        block = np.array(cups[self.target]) + radius * np.array([np.cos(angle), np.sin(angle)])
        return {"cups": [[float(v) for v in xy] for xy in cups], "block": [float(v) for v in block]}

    def _apply_layout(self, layout):
        if len(layout["cups"]) != 2:
            raise ValueError(f"layout: need two cups, got {layout['cups']}")
        for cup, (x, y) in zip(self.cups, layout["cups"]):
            self.sim.data.set_joint_qpos(cup.joints[0], np.array([x, y, TABLE_TOP_Z, 1.0, 0.0, 0.0, 0.0]))
        x, y = layout["block"]
        self.sim.data.set_joint_qpos(self.block.joints[0], np.array([x, y, TABLE_TOP_Z + BLOCK_HALF, 1, 0, 0, 0]))

    # ---------------------------------------------------------------- privileged state (experts, tests)
    def cup_pos(self, i: int) -> np.ndarray:
        """World position of cup i's rim centre (its origin)."""
        return self.sim.data.body_xpos[self._cup_bodies[i]].copy()

    def cup_upright_cos(self, i: int) -> float:
        return float(self.sim.data.body_xmat[self._cup_bodies[i]].reshape(3, 3)[2, 2])

    def block_pos(self) -> np.ndarray:
        """Privileged: observed only while uncovered (visible_object_state)."""
        return self.sim.data.body_xpos[self._block_body].copy()

    def block_height(self) -> float:
        """Height of the block's bottom above the table top."""
        return float(self.block_pos()[2] - BLOCK_HALF - TABLE_TOP_Z)

    def holds(self, arm: int, geoms: np.ndarray) -> bool:
        """Whether robot `arm` (0 right, 1 left) grasps the object: both finger pads touch it."""
        return all(self.geoms_touch(pad, geoms) for pad in self._pads[arm])

    def block_held(self) -> bool:
        return self.block_height() > self.grasp_height and self.holds(1, self._block_geoms)

    # ---------------------------------------------------------------- events
    def _reset_task(self):
        self.lift_times: list[float] = []
        self.grasp_times: list[float] = []
        self.return_times: list[float] = []
        self.cup_lifts = [0, 0]  # per cup: more than one is a re-inspection
        self._cup_up = [False, False]  # lift hysteresis: armed again once the cup rests on the table
        self._pending = [False, False]  # lifted and not yet put back
        self._placed = [False, False]  # came to rest while the right hand held it
        self._free = [0, 0]  # consecutive substeps resting on the table out of the right hand
        self.dropped: str | None = None  # what fell: "cup_front", "cup_back" or "block"

    def _task_substep(self):
        for i in range(2):
            self._cup_substep(i)
        self._block_substep()

    def _cup_substep(self, i: int):
        rim = self.cup_pos(i)[2] - TABLE_TOP_Z
        upright = self.cup_upright_cos(i)
        if upright < TIPPED_COS or rim + TABLE_TOP_Z < FALLEN_Z:
            self._drop(f"cup_{CUP_NAMES[i]}")
            return
        if not self._cup_up[i] and rim > self.lift_height:
            self._cup_up[i] = self._pending[i] = True
            self.cup_lifts[i] += 1
            self.lift_times.append(self.episode_time)
            return
        if not (rim < REST_HEIGHT and upright > UPRIGHT_COS):  # not resting on the table
            self._free[i] = 0
            return
        self._cup_up[i] = False
        if not self._pending[i]:
            return
        if self.holds(0, self._cup_geoms[i]):
            self._placed[i] = True  # set down in the hand: a return once the hand lets go
            self._free[i] = 0
            return
        self._free[i] += 1
        if self._free[i] < LET_GO_SUBSTEPS:
            return
        if self._placed[i]:
            self._pending[i] = self._placed[i] = False
            self._free[i] = 0
            self.return_times.append(self.episode_time)
        else:
            self._drop(f"cup_{CUP_NAMES[i]}")  # landed without the hand: it fell

    def _block_substep(self):
        height = self.block_height()
        if not self.grasp_times:
            if height > self.grasp_height and self.holds(1, self._block_geoms):
                self.grasp_times.append(self.episode_time)
        elif self.block_pos()[2] < FALLEN_Z or (height < 0.005 and not self.holds(1, self._block_geoms)):
            self._drop("block")  # back on the table (or the floor) without the left hand

    def _drop(self, what: str):
        if self.dropped is None:
            self.dropped = what

    def task_event_counts(self):
        return {"lift": len(self.lift_times), "grasp": len(self.grasp_times), "return": len(self.return_times)}

    def event_times(self):
        return {"lift": list(self.lift_times), "grasp": list(self.grasp_times), "return": list(self.return_times)}

    def failure_detail(self):
        # "dropped" covers a knocked-over cup and a lost block alike; which one tells a reach that is off
        # from a grasp that slips
        if self.dropped is not None:
            return f"{self.dropped} fell"
        if self.outcome is not None and self.outcome[0]:
            return None  # a success has nothing to add
        reason = self.outcome[1] if self.outcome else None
        if reason in ("re-inspection", "block_not_grasped", "cup_not_returned"):
            return None  # the reason says it
        # A timeout (or a protective stop) by the stage it stopped at: "back cup never lifted" after the front one
        # was put back is the point where the task needs its memory, "no cup lifted" a manipulation failure.
        if not any(self.cup_lifts):
            return "no cup lifted"
        if not self.cup_lifts[self.target]:
            return f"{CUP_NAMES[self.target]} cup never lifted"
        if not self.grasp_times:
            return "block never grasped"
        if any(self._pending):
            return "a cup not put back"
        return "not still at the end"

    def visible_object_state(self):
        """[pos(3), quat wxyz(4)] of the front cup and the back cup, then (observe_uncovered_block) of the
        block, zeros while a cup covers it (what the cameras show)."""
        data = self.sim.data
        cups = [np.concatenate([data.body_xpos[b], data.body_xquat[b]]) for b in self._cup_bodies]
        if not self.observe_uncovered_block:
            return np.concatenate(cups)
        block = (np.zeros(7) if self.block_covered()
                 else np.concatenate([data.body_xpos[self._block_body], data.body_xquat[self._block_body]]))
        return np.concatenate([*cups, block])

    def block_covered(self) -> bool:
        """Whether a cup stands over the block: its rim below the block's top and the block inside its rim."""
        block = self.block_pos()
        top = block[2] + BLOCK_HALF
        return any(self.cup_pos(i)[2] < top and np.linalg.norm(self.cup_pos(i)[:2] - block[:2]) < CUP_RADIUS
                   for i in range(len(self._cup_bodies)))

    @property
    def instruction(self):
        return INSTRUCTION

    # ---------------------------------------------------------------- outcome
    def _task_started(self):
        # Stillness means "done" only once the block was grasped or both cups were inspected: a pause at
        # the hover between the two cups is not the end of the episode.
        return bool(self.grasp_times) or min(self.cup_lifts) > 0

    def _task_outcome(self, settled):
        if max(self.cup_lifts) > 1:
            return settled, False, "re-inspection"
        if self.dropped is not None:
            return settled, False, "dropped"
        if not settled:
            return False, False, None
        if not self.block_held():
            return True, False, "block_not_grasped"
        if any(self._pending):
            return True, False, "cup_not_returned"
        return True, True, None
