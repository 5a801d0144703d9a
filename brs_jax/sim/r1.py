"""The Galaxea R1 as an MJCF robot, generated from ``assets/r1_kinematics.json`` (the URDF as data).

One body per URDF link with the URDF's joint origins, axes, limits and inertials (``inertiafromgeom`` off,
massless fixed frames); collision/visual geoms are the JSON's covering primitives. Differences from the URDF,
all deliberate:

* The swerve base (3 steer + 3 wheel joints) is replaced by a holonomic planar base: slide x, slide y and a
  yaw hinge on ``base_link``, driven by velocity servos. The real base is a velocity-controlled platform
  whose wheel dynamics the policy never sees; three planar DoF instead of nine keep the simulation fast and
  the base exactly at its ride height (the wheels stay as fixed, non-colliding bodies for their mass).
* Torso and arm joints carry position servos (the joint-impedance controller, ``controllers.py``); the
  links are gravity compensated, as the real controllers hold pose under gravity.
* Each gripper keeps its two prismatic fingers (0 = closed … 0.05 m), each with a position servo; the
  stroke in mm is 1000 × (finger1 + finger2).

Frames: the JSON's FK oracles are in the ``base_link`` frame; recorded point clouds, camera poses and the
crop boxes live in PyBullet's *base-COM* frame (``hardware_spec.md`` d), the ``base_link`` frame shifted by
``-BASE_COM_OFFSET`` (z 0.14087 m lower, x 3 mm larger). :func:`to_base_com` converts.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import xml.etree.ElementTree as ET
from importlib import resources
from typing import Any

import numpy as np

from brs_jax import layout
from brs_jax.r1_kinematics import rpy_to_mat

ASSET_PACKAGE = "brs_jax.sim.assets"
KINEMATICS_FILE = "r1_kinematics.json"

TORSO_JOINTS = tuple(f"torso_joint{i}" for i in range(1, 5))
LEFT_ARM_JOINTS = tuple(f"left_arm_joint{i}" for i in range(1, 7))
RIGHT_ARM_JOINTS = tuple(f"right_arm_joint{i}" for i in range(1, 7))
BASE_JOINTS = ("base_x", "base_y", "base_yaw")
GRIPPER_JOINTS = {
    "left": ("left_gripper_axis1", "left_gripper_axis2"),
    "right": ("right_gripper_axis1", "right_gripper_axis2"),
}
# Joints of the swerve modules that the planar base replaces (their links stay as fixed bodies).
SWERVE_JOINTS = (
    "servo_joint1",
    "servo_joint2",
    "servo_joint3",
    "wheel_joint1",
    "wheel_joint2",
    "wheel_joint3",
)
FINGER_TRAVEL = 0.05  # m per finger; stroke 100 mm = both fingers fully open

# Frames the rest of the simulator reads, exposed as sites of the same name.
HEAD_CAMERA = "zed2_left_camera_frame"
WRIST_CAMERAS = {"left": "left_zedm_left_camera_frame", "right": "right_zedm_left_camera_frame"}
GRIPPING_POINTS = {"left": "left_gripping_point", "right": "right_gripping_point"}


@functools.cache
def kinematics() -> dict[str, Any]:
    """The R1 data (joints, links, chains, FK oracles), shipped as package data."""
    text = resources.files(ASSET_PACKAGE).joinpath(KINEMATICS_FILE).read_text()
    return json.loads(text)


def base_com_offset() -> np.ndarray:
    """Position of the base COM in ``base_link`` (what PyBullet's base-COM frame is shifted by)."""
    return np.asarray(kinematics()["derived"]["base_link_com_offset_used_by_pybullet_kinematics"], np.float64)


def ground_z() -> float:
    """Height of the floor in the ``base_link`` frame (negative: base_link rides above the floor)."""
    return float(kinematics()["derived"]["ground_z_in_base_link"])


def to_base_com(xyz_base_link: Any) -> Any:
    """Points in the ``base_link`` frame → the base-COM frame of recorded data (same axes, shifted)."""
    return xyz_base_link - base_com_offset().astype(np.float32)


def mat_to_quat(mat: np.ndarray) -> np.ndarray:
    """Rotation matrix → unit quaternion (w, x, y, z), float64."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(mat, np.float64).reshape(9))
    return q


def _fmt(values: Any) -> str:
    return " ".join(repr(float(v)) for v in np.ravel(values))


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """Servo gains and actuator dynamics of the simulated R1 (the paper's arm gains by default).

    The torso gains are not published; ``torso_kp``/``torso_kd`` are chosen so the torso tracks a squat in
    well under a second and is critically damped with the arms extended (``docs/sim.md``).
    """

    arm_kp: tuple[float, ...] = layout.ARM_KP
    arm_kd: tuple[float, ...] = layout.ARM_KD
    # Reflected rotor inertia (kg m²) of arm joints 1-6; keeps the explicit kp stable at a 10 ms step.
    arm_armature: tuple[float, ...] = (0.1, 0.1, 0.05, 0.02, 0.02, 0.02)
    torso_kp: tuple[float, ...] = (6000.0, 4000.0, 2000.0, 600.0)
    torso_kd: tuple[float, ...] = (1000.0, 600.0, 250.0, 60.0)
    torso_armature: tuple[float, ...] = (1.0, 1.0, 0.5, 0.2)
    gripper_kp: float = 400.0  # N/m per finger
    gripper_kd: float = 20.0
    gripper_armature: float = 0.2  # kg, the finger drive's reflected inertia
    gripper_force: float = 60.0  # N per finger
    # Servo of the planar base (x, y, yaw): force = kp (pose_sp - q) + kv (v_sp - q̇), clipped.
    base_kp: tuple[float, float, float] = (20000.0, 20000.0, 2000.0)
    base_kv: tuple[float, float, float] = (8000.0, 8000.0, 800.0)
    base_force: tuple[float, float, float] = (1500.0, 1500.0, 600.0)
    gravity_compensation: bool = True
    # Speed cap of the joint-target tracker (rad/s; torso joints 1-4, then arm joints 1-6 of either arm). The
    # URDF's arm limits (7.5-25 rad/s) are far beyond what the paper's gains can follow: at those speeds the
    # wrists lag by a radian and overshoot their range by up to 0.2 rad when a target sits at a limit.
    max_joint_velocity: tuple[float, ...] = (2.5, 2.5, 2.5, 2.5, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0)


# Collision classes (contype bits); ``conaffinity`` lists what a geom collides with.
BIT_FLOOR = 1
BIT_FURNITURE = 2
BIT_OBJECT = 4
BIT_ROBOT = 8

ROBOT_RGBA = {
    "base": (0.25, 0.25, 0.27, 1.0),
    "torso": (0.88, 0.88, 0.86, 1.0),
    "arm": (0.80, 0.81, 0.82, 1.0),
    "wrist": (0.22, 0.22, 0.24, 1.0),
    "finger": (0.12, 0.12, 0.12, 1.0),
    "camera": (0.05, 0.05, 0.06, 1.0),
}


def _link_style(name: str) -> str:
    if name.startswith(("servo", "wheel", "base", "t265")):
        return "base"
    if "gripper_link" in name:
        return "finger"
    if "zed" in name:
        return "camera"
    if "arm_link" in name:
        return "wrist" if name[-1] in "456" else "arm"
    return "torso"


def _geom_from_primitive(parent: ET.Element, link: str, prim: dict[str, Any], affinity: int) -> None:
    attrs = {"name": f"{link}_geom", "material": f"r1_{_link_style(link)}"}
    t = prim["type"]
    if t == "box":
        attrs.update(type="box", pos=_fmt(prim["pos"]), size=_fmt(prim["size_half"]))
    elif t == "capsule":
        attrs.update(type="capsule", fromto=_fmt(prim["fromto"]), size=repr(float(prim["radius"])))
    elif t == "cylinder":
        axis = np.asarray(prim.get("axis", (0, 0, 1)), np.float64)
        c = np.asarray(prim["pos"], np.float64)
        h = float(prim["half_length"])
        attrs.update(
            type="cylinder", fromto=_fmt(np.r_[c - h * axis, c + h * axis]), size=repr(float(prim["radius"]))
        )
    else:
        raise ValueError(f"{KINEMATICS_FILE}: link {link!r} has an unknown primitive type {t!r}")
    attrs.update(
        contype=str(BIT_ROBOT if affinity else 0), conaffinity=str(affinity), group=str(_geom_group(link))
    )
    ET.SubElement(parent, "geom", attrs)


# Geom groups: 0 scene, 1 robot links the cameras see, 2 small robot parts that are only drawn (swerve modules,
# camera housings, the T265: the point cloud's rays skip them, which saves a third of the ray tests).
GROUP_ROBOT = 1
GROUP_ROBOT_DETAIL = 2


def _geom_group(link: str) -> int:
    detail = link.startswith(("servo", "wheel", "t265")) or _link_style(link) == "camera"
    return GROUP_ROBOT_DETAIL if detail else GROUP_ROBOT


def _inertial(parent: ET.Element, link: dict[str, Any]) -> None:
    if not link.get("mass"):
        return
    inertia = link["inertial"]["inertia"]
    ET.SubElement(
        parent,
        "inertial",
        {
            "pos": _fmt(link["inertial"]["origin"]["xyz"]),
            "mass": repr(float(link["mass"])),
            "fullinertia": _fmt([inertia[k] for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")]),
        },
    )


def robot_body(
    cfg: RobotConfig,
    colliding_links: dict[str, int],
    base_pos: tuple[float, float, float],
    attachments: dict[str, list[ET.Element]] | None = None,
) -> ET.Element:
    """The ``base_link`` body with the whole R1 tree beneath it.

    Args:
      cfg: gains (only ``gravity_compensation`` is read here; servos are in :func:`robot_actuators`).
      colliding_links: links whose primitive takes part in contacts, with the collision classes (``BIT_*``)
        each collides with; all other links are visual only (the real R1 has no self-collision checks either).
      base_pos: world position of ``base_link`` at zero base joints (z = ride height above the floor).
      attachments: extra elements (e.g. a tool geom and its site) per link name, in that link's frame.
    """
    kin = kinematics()
    links = {ln["name"]: ln for ln in kin["links"]}
    children: dict[str, list[dict[str, Any]]] = {}
    for j in kin["joints"]:
        children.setdefault(j["parent"], []).append(j)

    base = ET.Element("body", {"name": "base_link", "pos": _fmt(base_pos)})
    ET.SubElement(base, "joint", {"name": "base_x", "type": "slide", "axis": "1 0 0", "damping": "0"})
    ET.SubElement(base, "joint", {"name": "base_y", "type": "slide", "axis": "0 1 0", "damping": "0"})
    ET.SubElement(base, "joint", {"name": "base_yaw", "type": "hinge", "axis": "0 0 1", "damping": "0"})
    _populate(base, "base_link", links, children, cfg, colliding_links, attachments or {})
    return base


def _populate(
    body: ET.Element,
    name: str,
    links: dict[str, dict[str, Any]],
    children: dict[str, list[dict[str, Any]]],
    cfg: RobotConfig,
    colliding: dict[str, int],
    attachments: dict[str, list[ET.Element]],
) -> None:
    link = links[name]
    _inertial(body, link)
    prim = (link.get("primitive") or {}).get("suggested")
    if prim is not None:
        _geom_from_primitive(body, name, prim, colliding.get(name, 0))
    ET.SubElement(body, "site", {"name": name, "size": "0.005", "rgba": "1 0 0 0", "group": "5"})
    for el in attachments.get(name, []):
        body.append(el)
    moving = {"torso", "arm", "finger"}
    if cfg.gravity_compensation and link.get("mass") and _link_style(name) in moving | {"wrist", "camera"}:
        body.set("gravcomp", "1")
    for j in children.get(name, []):
        child = ET.SubElement(
            body,
            "body",
            {
                "name": j["child"],
                "pos": _fmt(j["origin"]["xyz"]),
                "quat": _fmt(mat_to_quat(rpy_to_mat(j["origin"]["rpy"]))),
            },
        )
        if j["type"] in ("revolute", "prismatic") and j["name"] not in SWERVE_JOINTS:
            lim = j["limit"]
            ET.SubElement(
                child,
                "joint",
                {
                    "name": j["name"],
                    "type": "hinge" if j["type"] == "revolute" else "slide",
                    "axis": _fmt(j["axis"]),
                    "range": _fmt((lim["lower"], lim["upper"])),
                    "limited": "true",
                    "armature": repr(_armature(j["name"], cfg)),
                },
            )
        _populate(child, j["child"], links, children, cfg, colliding, attachments)


def _armature(joint: str, cfg: RobotConfig) -> float:
    if joint in TORSO_JOINTS:
        return float(cfg.torso_armature[TORSO_JOINTS.index(joint)])
    if joint.startswith(("left_arm", "right_arm")):
        return float(cfg.arm_armature[int(joint[-1]) - 1])
    return float(cfg.gripper_armature)


def robot_actuators(cfg: RobotConfig) -> list[ET.Element]:
    """Actuators in ``ACTUATOR_ORDER``: base velocity servos, torso, left arm, right arm, fingers."""
    kin = kinematics()
    effort = {j["name"]: j["limit"]["effort"] for j in kin["joints"] if j.get("limit")}
    out = []
    for name, kp, kv, f in zip(BASE_JOINTS, cfg.base_kp, cfg.base_kv, cfg.base_force):
        out.append(
            ET.Element(
                "general",
                {
                    "name": name,
                    "joint": name,
                    "gainprm": "1",
                    "biastype": "affine",
                    "biasprm": _fmt((0.0, -kp, -kv)),
                    "forcerange": _fmt((-f, f)),
                },
            )
        )

    def position(joint: str, kp: float, kd: float, force: float) -> ET.Element:
        return ET.Element(
            "position",
            {
                "name": joint,
                "joint": joint,
                "kp": repr(kp),
                "kv": repr(kd),
                "forcerange": _fmt((-force, force)),
            },
        )

    for i, j in enumerate(TORSO_JOINTS):
        out.append(position(j, cfg.torso_kp[i], cfg.torso_kd[i], effort[j]))
    for joints in (LEFT_ARM_JOINTS, RIGHT_ARM_JOINTS):
        for i, j in enumerate(joints):
            out.append(position(j, cfg.arm_kp[i], cfg.arm_kd[i], effort[j]))
    for side in ("left", "right"):
        for j in GRIPPER_JOINTS[side]:
            out.append(position(j, cfg.gripper_kp, cfg.gripper_kd, cfg.gripper_force))
    return out


ACTUATOR_ORDER: tuple[str, ...] = (
    *BASE_JOINTS,
    *TORSO_JOINTS,
    *LEFT_ARM_JOINTS,
    *RIGHT_ARM_JOINTS,
    *GRIPPER_JOINTS["left"],
    *GRIPPER_JOINTS["right"],
)


def robot_materials() -> list[ET.Element]:
    return [ET.Element("material", {"name": f"r1_{k}", "rgba": _fmt(v)}) for k, v in ROBOT_RGBA.items()]
