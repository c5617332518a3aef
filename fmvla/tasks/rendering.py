"""Fast offscreen rendering settings and camera helpers for robosuite envs on a headless CPU.

robosuite's defaults render a 640x480 4x-multisampled offscreen buffer with reflections and a
skybox, which costs ~65 ms per small frame under Mesa llvmpipe. Matching the buffer to the camera
size, turning multisampling off and dropping reflection/skybox makes small frames ~3x cheaper.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

# robosuite forces EGL when MUJOCO_GL is unset; EGL works headless with Mesa, no apt install needed.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def fast_render_xml(xml: str, width: int, height: int) -> str:
    """Set the offscreen buffer to the camera size and disable multisampling in a model XML."""
    root = ET.fromstring(xml)
    visual = root.find("visual")
    if visual is None:
        visual = ET.SubElement(root, "visual")
    for tag, attrs in (("quality", {"offsamples": "0"}), ("global", {"offwidth": str(width), "offheight": str(height)})):
        elem = visual.find(tag)
        if elem is None:
            elem = ET.SubElement(visual, tag)
        elem.attrib.update(attrs)
    return ET.tostring(root, encoding="unicode")


def disable_expensive_flags(render_context) -> None:
    """Reflections and the skybox are the costliest parts of a llvmpipe frame and carry no task information."""
    render_context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    render_context.scn.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0


def look_at_quat(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) for a camera at `pos` looking at `target`.

    MuJoCo cameras look along their local -z axis with +y up.
    """
    pos, target, up = (np.asarray(v, dtype=float) for v in (pos, target, up))
    back = pos - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    rot = np.stack([right, cam_up, back], axis=1)  # columns: camera x, y, z in world
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.flatten())
    return quat


def paint_collision_geoms_like_visuals(model) -> None:
    """Give each collision geom (group 0) the colour of its body's first visual geom (group 1).

    Rendering collision geoms instead of visual meshes is ~5x cheaper under llvmpipe (the Panda's
    visual meshes are dense), but robosuite colours collision geoms with debug colours. Recolouring
    them keeps the scene's look (a blue button stays blue) at the cheap geometry.
    """
    visual_rgba = {}
    for g in range(model.ngeom):
        if model.geom_group[g] == 1 and model.geom_bodyid[g] not in visual_rgba:
            mat = model.geom_matid[g]
            visual_rgba[model.geom_bodyid[g]] = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
    for g in range(model.ngeom):
        if model.geom_group[g] == 0 and model.geom_bodyid[g] in visual_rgba:
            model.geom_rgba[g] = visual_rgba[model.geom_bodyid[g]]
            model.geom_rgba[g][3] = 1.0
