"""Task 3 of the paper: wipe a bowl with a sponge back and forth for N rounds, then release it.

The bowl is fixed to the table and built from geoms (a flat bottom and a ring of tilted wall
segments: MuJoCo would collide a concave mesh as its convex hull). The sponge is a light, soft box
on a free joint. Wiping runs along the world y axis ("left" rim zone at +y, "right" at -y as the
robot sees it).

A *stroke* counts when the sponge, touching the bowl, travels from one rim zone to the other without
losing contact for longer than `contact_gap_s`; a *round* is two strokes (there and back). Partial
passes (turning back before the far rim zone) and passes that lose contact in the middle do not
count. Contact and position are checked at every physics substep.
"""

from __future__ import annotations

import mujoco
import numpy as np
from robosuite.models.objects import BoxObject, CompositeObject
from robosuite.utils.mjcf_utils import add_to_dict

from fmvla.tasks.base import TABLE_TOP_Z, BimanualWrenchEnv

ROUND_WORDS = {1: "one round", 2: "two rounds", 3: "three rounds"}
BOWL_HEIGHT = 0.03  # m


def wipe_instruction(target: int) -> str:
    return f"Wipe the bowl with a sponge back and forth for {ROUND_WORDS[target]}."


class BowlObject(CompositeObject):
    """A shallow open bowl: a bottom disc plus `segments` tilted boxes forming the sloped wall."""

    def __init__(self, name, bottom_radius=0.05, rim_radius=0.11, height=BOWL_HEIGHT, wall=0.008, segments=16,
                 rgba=(0.92, 0.9, 0.85, 1.0)):
        self.bottom_radius, self.rim_radius, self.height = bottom_radius, rim_radius, height
        self.bottom_thickness = 0.008
        args = {}
        half_h = height / 2.0
        add_to_dict(args, geom_types="cylinder", geom_locations=(0.0, 0.0, -half_h + self.bottom_thickness / 2),
                    geom_quats=(1.0, 0.0, 0.0, 0.0), geom_sizes=(bottom_radius + wall, self.bottom_thickness / 2),
                    geom_names="bottom", geom_rgbas=rgba, geom_frictions=(0.2, 0.005, 0.0001), geom_condims=3)
        rise = height - self.bottom_thickness
        run = rim_radius - bottom_radius
        slope_len = float(np.hypot(run, rise))
        tilt = float(np.arctan2(rise, run))
        r_mid = (bottom_radius + rim_radius) / 2.0
        z_mid = -half_h + self.bottom_thickness + rise / 2.0
        seg_half_width = 1.15 * np.pi * r_mid / segments  # a little overlap: no gaps between segments
        # Each wall box's inner face lies on the line from the bottom's edge to the rim, so the inside is
        # one smooth slope with no step where the wall meets the bottom.
        r_c = r_mid + wall / 2 * np.sin(tilt)
        z_c = z_mid - wall / 2 * np.cos(tilt)
        for i in range(segments):
            yaw = 2.0 * np.pi * i / segments
            # rotate about local y by -tilt (the wall rises outward), then about world z by yaw
            q_yaw = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            q_tilt = np.array([np.cos(-tilt / 2), 0.0, np.sin(-tilt / 2), 0.0])
            add_to_dict(args, geom_types="box", geom_locations=(r_c * np.cos(yaw), r_c * np.sin(yaw), z_c),
                        geom_quats=tuple(_quat_mul(q_yaw, q_tilt)), geom_sizes=(slope_len / 2, seg_half_width, wall / 2),
                        geom_names=f"wall{i}", geom_rgbas=rgba, geom_frictions=(0.2, 0.005, 0.0001), geom_condims=3)
        # Soft solref/solimp here (the bowl has contact priority, see WipeEnv) make the sponge-bowl
        # contact compliant like a squashed sponge, while the sponge stays firm between the fingers.
        super().__init__(name=name, total_size=(rim_radius + wall, rim_radius + wall, half_h), joints=None,
                         locations_relative_to_center=True, density=500.0, solref=(0.02, 1.0),
                         solimp=(0.8, 0.95, 0.004), **args)

    def surface_height(self, u: float) -> float:
        """Height of the inner surface above the bowl's base at distance |u| from its centre."""
        r = abs(u)
        base = self.bottom_thickness
        if r <= self.bottom_radius:
            return base
        frac = min((r - self.bottom_radius) / (self.rim_radius - self.bottom_radius), 1.0)
        return base + frac * (self.height - base)


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


class WipeEnv(BimanualWrenchEnv):
    task_name = "wipe"
    SPONGE_HALF = (0.03, 0.022, 0.022)  # m
    SPONGE_GRASP_OPENING = 2 * SPONGE_HALF[0] / 0.08  # gripper opening with the pads on its long sides
    GRASP_OPENING_TOLERANCE = 0.06  # of the opening (~5 mm of finger span): squeeze and soft contact

    def __init__(
        self,
        *,
        targets: tuple[int, ...] | list[int] = (1, 2, 3),
        bowl_x_range: tuple[float, float] = (0.0, 0.06),
        bowl_y_range: tuple[float, float] = (-0.14, -0.08),
        sponge_x_range: tuple[float, float] = (-0.13, -0.07),
        sponge_y_range: tuple[float, float] = (-0.36, -0.30),
        rim_zone: float = 0.045,
        contact_gap_s: float = 0.15,
        **kwargs,
    ):
        bad = [t for t in targets if t not in ROUND_WORDS]
        if bad:
            raise ValueError(f"targets: {bad} not supported; valid: {sorted(ROUND_WORDS)}")
        if not 0.0 < rim_zone < 0.11:
            raise ValueError(f"rim_zone must be inside the bowl (0, 0.11) m, got {rim_zone}")
        self.targets = tuple(int(t) for t in targets)
        self.bowl_x_range, self.bowl_y_range = tuple(bowl_x_range), tuple(bowl_y_range)
        self.sponge_x_range, self.sponge_y_range = tuple(sponge_x_range), tuple(sponge_y_range)
        self.rim_zone = float(rim_zone)
        self.contact_gap_s = float(contact_gap_s)
        super().__init__(**kwargs)

    # ---------------------------------------------------------------- scene
    def _load_task_objects(self, arena):
        self.bowl = BowlObject("bowl")
        self.sponge = BoxObject(name="sponge", size=self.SPONGE_HALF, rgba=(0.95, 0.8, 0.15, 1.0),
                                density=80.0, friction=(1.5, 0.05, 0.0001), solref=(0.004, 1.0),
                                solimp=(0.95, 0.99, 0.001))
        # Torsional friction (condim 4) stops the sponge pivoting about the fingers' pinch axis when its
        # leading edge drags on the bowl, as a real sponge squeezed between two pads would not pivot.
        for geom in self.sponge.get_obj().iter("geom"):
            geom.set("condim", "4")
        # The bowl sets the sponge-bowl contact (priority): low friction and soft, like a sponge sliding on
        # glaze, while the sponge keeps a firm, high-friction contact with the gripper pads.
        for geom in self.bowl.get_obj().iter("geom"):
            geom.set("priority", "1")
        return [self.bowl, self.sponge]

    def edit_model_xml(self, xml_str):
        # Elliptic friction cones with a high impedance ratio reduce the slow slip of held objects that
        # MuJoCo's soft contacts allow. Even so, pressing a sponge held by the Panda's 20 N fingers makes it
        # creep up between them, so a closed grasp also engages a weld ("grasp assist", see _task_step):
        # the wiping forces still pass through the hand, so the wrist sensor sees them as on a real robot.
        import xml.etree.ElementTree as ET

        root = ET.fromstring(super().edit_model_xml(xml_str))
        option = root.find("option")
        if option is None:
            option = ET.SubElement(root, "option")
        option.set("cone", "elliptic")
        option.set("impratio", "10")
        equality = root.find("equality")
        if equality is None:
            equality = ET.SubElement(root, "equality")
        ET.SubElement(equality, "weld", name="sponge_grasp", body1=self.robots[0].gripper["right"].root_body,
                      body2=self.sponge.root_body, active="false", solref="0.01 1")
        return ET.tostring(root, encoding="unicode")

    def _setup_task_references(self):
        model = self.sim.model
        self._bowl_body = model.body_name2id(self.bowl.root_body)
        self._sponge_body = model.body_name2id(self.sponge.root_body)
        self._bowl_geoms = self.named_geom_mask(self.bowl.contact_geoms)
        self._sponge_geoms = self.named_geom_mask(self.sponge.contact_geoms)
        self._gripper = self.robots[0].gripper["right"]
        self._grasp_weld = mujoco.mj_name2id(model._model, mujoco.mjtObj.mjOBJ_EQUALITY, "sponge_grasp")
        self._hand_body = model.body_name2id(self._gripper.root_body)

    def _sample_layout(self, rng):
        return {
            "bowl_pos": [float(rng.uniform(*self.bowl_x_range)), float(rng.uniform(*self.bowl_y_range)),
                         TABLE_TOP_Z + BOWL_HEIGHT / 2.0],
            "sponge_pos": [float(rng.uniform(*self.sponge_x_range)), float(rng.uniform(*self.sponge_y_range)),
                           TABLE_TOP_Z + self.SPONGE_HALF[2]],
            "sponge_yaw": float(rng.uniform(-0.15, 0.15)),
        }

    def _apply_layout(self, layout):
        self.sim.model.body_pos[self._bowl_body] = layout["bowl_pos"]
        yaw = layout["sponge_yaw"]
        quat = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        self.sim.data.set_joint_qpos(self.sponge.joints[0], np.concatenate([layout["sponge_pos"], quat]))

    # ---------------------------------------------------------------- geometry helpers (experts use them too)
    def bowl_center(self) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self._bowl_body])

    def bowl_base_z(self) -> float:
        return float(self.bowl_center()[2] - self.bowl.height / 2.0)

    def sponge_pos(self) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self._sponge_body])

    def sponge_offset(self) -> float:
        """Sponge position along the wipe axis relative to the bowl centre (+ = left rim side)."""
        return float(self.sponge_pos()[1] - self.bowl_center()[1])

    def sponge_touches_bowl(self) -> bool:
        return self.geoms_touch(self._sponge_geoms, self._bowl_geoms)

    def sponge_grasped(self) -> bool:
        return bool(self._check_grasp(gripper=self._gripper, object_geoms=self.sponge))

    # ---------------------------------------------------------------- events
    def _reset_task(self):
        self.stroke_times: list[float] = []
        self.round_times: list[float] = []
        self.broken_strokes = 0
        self._stroke_from: str | None = None  # rim zone the current stroke started in
        self._last_contact = -np.inf
        self._was_grasped = False
        self.dropped = False
        self._set_grasp_weld(False)

    def _zone(self, u: float) -> str | None:
        if u >= self.rim_zone:
            return "left"
        if u <= -self.rim_zone:
            return "right"
        return None

    def _task_substep(self):
        now = self.episode_time
        if self.sponge_touches_bowl():
            if now - self._last_contact > self.contact_gap_s and self._stroke_from is not None:
                self.broken_strokes += 1  # contact was lost mid-stroke: that stroke is void
                self._stroke_from = None
            self._last_contact = now
            zone = self._zone(self.sponge_offset())
            if zone is not None:
                if self._stroke_from is not None and zone != self._stroke_from:
                    self.stroke_times.append(now)
                    if len(self.stroke_times) % 2 == 0:
                        self.round_times.append(now)
                self._stroke_from = zone
        elif now - self._last_contact > self.contact_gap_s and self._stroke_from is not None:
            if self._zone(self.sponge_offset()) is None:
                self.broken_strokes += 1  # lifted off in the middle of the bowl
            self._stroke_from = None

    def task_event_counts(self):
        return {"round": len(self.round_times), "stroke": len(self.stroke_times)}

    def event_times(self):
        return {"round": list(self.round_times), "stroke": list(self.stroke_times)}

    def visible_object_state(self):
        data = self.sim.data
        return np.concatenate([data.body_xpos[self._sponge_body], data.body_xquat[self._sponge_body],
                               data.body_xpos[self._bowl_body], data.body_xquat[self._bowl_body]])

    @property
    def instruction(self):
        return wipe_instruction(self.target)

    # ---------------------------------------------------------------- outcome
    def _set_grasp_weld(self, on: bool) -> None:
        data, model = self.sim.data._data, self.sim.model._model
        if on:  # hold the sponge where it is now in the hand
            hand_pos, hand_quat = data.xpos[self._hand_body], data.xquat[self._hand_body]
            inv = np.zeros(4)
            mujoco.mju_negQuat(inv, hand_quat)
            rel_pos, rel_quat = np.zeros(3), np.zeros(4)
            mujoco.mju_rotVecQuat(rel_pos, data.xpos[self._sponge_body] - hand_pos, inv)
            mujoco.mju_mulQuat(rel_quat, inv, data.xquat[self._sponge_body])
            model.eq_data[self._grasp_weld, 0:3] = 0.0
            model.eq_data[self._grasp_weld, 3:6] = rel_pos
            model.eq_data[self._grasp_weld, 6:10] = rel_quat
            model.eq_data[self._grasp_weld, 10] = 1.0
        data.eq_active[self._grasp_weld] = 1 if on else 0
        self.welded = on

    def fingers_close_on_sponge(self) -> bool:
        """A real grasp: both pads touch the sponge, the fingers stopped near its width (not closed on
        nothing, not merely resting open on it), and the fingertips between its faces (below its top,
        inside its footprint), so a closed hand pushing the sponge stays a push."""
        opening = self.gripper_openings()[0]
        if abs(opening - self.SPONGE_GRASP_OPENING) > self.GRASP_OPENING_TOLERANCE or not self.sponge_grasped():
            return False
        data = self.sim.data
        rot = data.body_xmat[self._sponge_body].reshape(3, 3)
        tip = rot.T @ (data.site_xpos[self._eef_site["right"]] - data.body_xpos[self._sponge_body])
        return bool(np.all(np.abs(tip) < self.SPONGE_HALF))

    def _task_step(self):
        opening = self.gripper_openings()[0]
        if not self.welded and self.fingers_close_on_sponge():
            self._set_grasp_weld(True)
        elif self.welded and opening > self.SPONGE_GRASP_OPENING + 0.08:
            self._set_grasp_weld(False)  # the fingers opened: let go
        self._was_grasped |= self.welded
        # Letting go anywhere but over the bowl drops the sponge, before the N-th round or after it.
        if self._was_grasped and not self.welded:
            off = self.sponge_pos()[:2] - self.bowl_center()[:2]
            self.dropped |= bool(np.linalg.norm(off) > self.bowl.rim_radius)

    def _task_started(self):
        return self._was_grasped

    def failure_detail(self):
        # a timeout with no stroke is either a missed grasp or a held sponge that never reached the bowl
        if not self._was_grasped:
            return "sponge never grasped"
        if self.dropped:
            return "sponge let go outside the bowl"
        succeeded = self.outcome is not None and self.outcome[0]
        if len(self.round_times) == self.target and not succeeded:  # the count was right, the ending did not come
            return "sponge held after the last round" if self.welded else "not still after the last round"
        return None

    def _task_outcome(self, settled):
        rounds = len(self.round_times)
        if rounds > self.target:
            return False, False, "overcount"
        if self.dropped:
            return False, False, "sponge_dropped"
        if settled:
            if rounds == self.target and not self.welded:
                return True, True, None
            return True, False, "contact_broken" if self.broken_strokes else "undercount"
        return False, False, None
