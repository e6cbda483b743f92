"""Scene assembly: Panda (assets/panda.xml) + table (assets/table.xml) + a task fragment.

The table top is the plane z = 0; the robot base stands at the origin facing +x. The
`front` camera looks at the workspace from +x; the `wrist` camera sits on the hand.

Geom collision bits (keep MJX's static contact list short):
  robot (hand, finger pads)  contype=1 conaffinity=0   -> never robot-robot
  table plane                contype=0 conaffinity=1
  task objects               contype=1 conaffinity=1   (or 0/0 for visual markers)
"""

from __future__ import annotations

import dataclasses
import pathlib
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

ASSETS = pathlib.Path(__file__).parent / "assets"

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
N_ARM = 7
N_ROBOT_QPOS = 9  # 7 arm + 2 fingers; task joints follow in qpos order
EE_SITE = "ee"
# Home posture (Menagerie keyframe "home"): gripper pointing down at ~(0.31, 0, 0.49).
HOME_QPOS = np.array([0.0, 0.0, 0.0, -1.57079, 0.0, 1.57079, -0.7853, 0.04, 0.04], np.float32)
FINGER_OPEN = 0.04  # per-finger opening (m)
TABLE_Z = 0.0

# Scene geoms whose colour the split changes (see env.py).
SCENE_GEOMS = ("table", "floor", "backdrop")

FRONT_CAM_FOVY = 58.0  # the renderer needs one fovy for all cameras (= wrist fovy in panda.xml)
# Poses (position, look-at point; m) of the `front` camera, `EnvConfig.front_view`: "scene" sees
# the robot, the table and the backdrop; "table" sits closer, so the workspace (x 0.38-0.66,
# y -0.22-0.22) and the gripper above it fill the image and its objects get about 1.7 times
# the pixels per side (the renderer's single fovy rules out zooming instead).
FRONT_VIEWS = {
    "scene": ((1.05, 0.45, 0.72), (0.45, 0.0, 0.15)),
    "table": ((0.92, 0.26, 0.48), (0.50, 0.0, 0.10)),
}


def _lookat_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF camera `xyaxes` for a camera at `pos` looking at `target` (camera looks along -z)."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return " ".join(f"{v:.6f}" for v in (*x, *y))


def _parse_fragment(fragment: str) -> list[ET.Element]:
    try:
        root = ET.fromstring(f"<worldbody>{fragment}</worldbody>")
    except ET.ParseError as e:
        raise ValueError(f"task scene_xml() is not valid MJCF worldbody content: {e}") from None
    return list(root)


def build_scene_xml(task_fragment: str = "", extra_xml: str = "", front_view: str = "scene") -> str:
    """Full MJCF string: panda + table + cameras + `task_fragment` (children of <worldbody>).

    `extra_xml`: optional top-level MJCF sections (e.g. "<equality>...</equality>") from a task.
    `front_view`: the `front` camera's pose, a key of FRONT_VIEWS.
    """
    if front_view not in FRONT_VIEWS:
        raise ValueError(f"unknown front view {front_view!r}; choose one of {', '.join(FRONT_VIEWS)}")
    cam_pos, cam_lookat = FRONT_VIEWS[front_view]
    panda = ET.parse(ASSETS / "panda.xml").getroot()
    table = ET.parse(ASSETS / "table.xml").getroot()
    wb = panda.find("worldbody")
    for i, el in enumerate(table.find("worldbody")):
        wb.insert(i, el)
    cam = ET.Element(
        "camera",
        name="front",
        mode="fixed",
        pos=" ".join(map(str, cam_pos)),
        xyaxes=_lookat_xyaxes(cam_pos, cam_lookat),
        fovy=str(FRONT_CAM_FOVY),
    )
    wb.insert(0, cam)
    for el in _parse_fragment(task_fragment):
        wb.append(el)
    if extra_xml.strip():
        try:
            extra = ET.fromstring(f"<mujoco>{extra_xml}</mujoco>")
        except ET.ParseError as e:
            raise ValueError(f"task extra MJCF is not valid: {e}") from None
        for el in extra:
            existing = panda.find(el.tag)
            if existing is not None and el.tag in ("equality", "tendon", "actuator", "contact"):
                existing.extend(list(el))
            else:
                panda.append(el)
    return ET.tostring(panda, encoding="unicode")


def load_model(task_fragment: str = "", extra_xml: str = "") -> mujoco.MjModel:
    xml = build_scene_xml(task_fragment, extra_xml)
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        raise ValueError(f"scene MJCF failed to compile (check the task's scene_xml()): {e}") from None


@dataclasses.dataclass(frozen=True)
class RobotIndex:
    """Static indices into an mj_model for the robot (numpy / python ints)."""

    arm_qpos: np.ndarray  # [7] qpos addresses of the arm joints
    arm_dof: np.ndarray  # [7] dof addresses
    finger_qpos: np.ndarray  # [2]
    jnt_lo: np.ndarray  # [7] arm joint lower limits
    jnt_hi: np.ndarray  # [7]
    ee_site: int
    ee_body: int
    n_act: int


def robot_index(m: mujoco.MjModel) -> RobotIndex:
    jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ARM_JOINTS]
    fid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in FINGER_JOINTS]
    if min(jid + fid) < 0:
        raise ValueError("model lacks the Panda joints (build it with envs_mjx.panda.build_scene_xml)")
    qadr = m.jnt_qposadr[jid]
    if not np.array_equal(qadr, np.arange(N_ARM)) or not np.array_equal(m.jnt_qposadr[fid], [7, 8]):
        raise ValueError("Panda joints must come first in qpos (task bodies go after the robot)")
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, EE_SITE)
    return RobotIndex(
        arm_qpos=np.asarray(qadr),
        arm_dof=np.asarray(m.jnt_dofadr[jid]),
        finger_qpos=np.asarray(m.jnt_qposadr[fid]),
        jnt_lo=m.jnt_range[jid, 0].astype(np.float32),
        jnt_hi=m.jnt_range[jid, 1].astype(np.float32),
        ee_site=int(site),
        ee_body=int(m.site_bodyid[site]),
        n_act=int(m.nu),
    )


def geom_id(m: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    if i < 0:
        raise ValueError(f"no geom named {name!r} in the scene")
    return int(i)
