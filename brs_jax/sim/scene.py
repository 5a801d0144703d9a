"""Assembling a full MJCF (R1 + a task's scene) and the physics options that make MJX fast and stable.

Every task builds its scene out of plain MJCF elements and calls :func:`build_model`; the same compiled
``mujoco.MjModel`` feeds MJX (``mjx.put_model``), native MuJoCo (benchmarks, rendering) and the renderer.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from typing import Literal

import mujoco

from brs_jax import layout
from brs_jax.sim import r1


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Solver settings, chosen by measurement (``docs/sim.md``, ``benchmarks/bench_sim.py``).

    ``timestep`` must divide the 10 ms controller tick; Newton with a few iterations, the pyramidal cone
    and a capped contact count are what make MJX fast on the CPU without losing resting contacts.
    """

    timestep: float = 0.01
    solver: Literal["newton", "cg"] = "newton"
    iterations: int = 3
    ls_iterations: int = 6
    cone: Literal["pyramidal", "elliptic"] = "pyramidal"
    # Keep only the deepest contacts (MJX custom numerics); -1 = unlimited.
    max_contact_points: int = 24
    max_geom_pairs: int = 8
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)

    @property
    def substeps(self) -> int:
        """Physics steps per 100 Hz controller tick."""
        n = round(1.0 / layout.CONTROL_HZ / self.timestep)
        if n < 1 or abs(n * self.timestep - 1.0 / layout.CONTROL_HZ) > 1e-9:
            raise ValueError(
                f"PhysicsConfig.timestep={self.timestep} must divide the controller tick "
                f"{1.0 / layout.CONTROL_HZ} s (e.g. 0.01, 0.005, 0.0025)"
            )
        return n


@dataclasses.dataclass
class Scene:
    """What a task adds to the world: bodies/geoms, materials/textures, equality constraints."""

    worldbody: list[ET.Element] = dataclasses.field(default_factory=list)
    assets: list[ET.Element] = dataclasses.field(default_factory=list)
    equality: list[ET.Element] = dataclasses.field(default_factory=list)
    base_pos: tuple[float, float] = (0.0, 0.0)
    # Elements added to robot links (a tool held in a gripper), by link name.
    robot_attachments: dict[str, list[ET.Element]] = dataclasses.field(default_factory=dict)


def floor_and_lights(root_assets: list[ET.Element]) -> list[ET.Element]:
    """A checkered floor plane (collides with objects and the robot's hands) and two lights."""
    root_assets.append(
        ET.Element(
            "texture",
            {
                "name": "floor_tex",
                "type": "2d",
                "builtin": "checker",
                "rgb1": "0.55 0.52 0.48",
                "rgb2": "0.47 0.44 0.40",
                "width": "256",
                "height": "256",
            },
        )
    )
    root_assets.append(
        ET.Element(
            "material",
            {"name": "floor", "texture": "floor_tex", "texrepeat": "8 8", "rgba": "0.52 0.49 0.45 1"},
        )
    )
    return [
        ET.Element(
            "geom",
            {
                "name": "floor",
                "type": "plane",
                "size": "0 0 0.05",
                "material": "floor",
                "contype": str(r1.BIT_FLOOR),
                "conaffinity": "0",
            },
        ),
        ET.Element(
            "light",
            {"name": "sun", "pos": "0 0 4", "dir": "0 0 -1", "directional": "true", "diffuse": "0.6 0.6 0.6"},
        ),
        ET.Element("light", {"name": "fill", "pos": "2 -2 3", "dir": "-1 1 -1.5", "diffuse": "0.3 0.3 0.3"}),
    ]


def build_xml(
    scene: Scene,
    *,
    robot: r1.RobotConfig,
    physics: PhysicsConfig,
    colliding_links: dict[str, int],
    model_name: str,
) -> str:
    """The MJCF text of the R1 standing in ``scene``."""
    root = ET.Element("mujoco", {"model": model_name})
    ET.SubElement(
        root,
        "compiler",
        {"angle": "radian", "inertiafromgeom": "false", "autolimits": "true", "fusestatic": "true"},
    )
    ET.SubElement(
        root,
        "option",
        {
            "timestep": repr(physics.timestep),
            "integrator": "implicitfast",
            "solver": physics.solver.upper() if physics.solver == "cg" else "Newton",
            "iterations": str(physics.iterations),
            "ls_iterations": str(physics.ls_iterations),
            "cone": physics.cone,
            "jacobian": "dense",
        },
    )
    ET.SubElement(root, "size", {"memory": "8M"})
    custom = ET.SubElement(root, "custom")
    ET.SubElement(custom, "numeric", {"name": "max_contact_points", "data": str(physics.max_contact_points)})
    ET.SubElement(custom, "numeric", {"name": "max_geom_pairs", "data": str(physics.max_geom_pairs)})
    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "global", {"offwidth": "640", "offheight": "480"})
    ET.SubElement(visual, "quality", {"shadowsize": "1024"})
    default = ET.SubElement(root, "default")
    ET.SubElement(default, "geom", {"friction": " ".join(repr(f) for f in physics.friction), "condim": "3"})

    asset = ET.SubElement(root, "asset")
    scene_assets: list[ET.Element] = []
    world = ET.SubElement(root, "worldbody")
    for el in floor_and_lights(scene_assets):
        world.append(el)
    for el in [*r1.robot_materials(), *scene_assets, *scene.assets]:
        asset.append(el)
    base_pos = (scene.base_pos[0], scene.base_pos[1], -r1.ground_z())
    world.append(r1.robot_body(robot, colliding_links, base_pos, scene.robot_attachments))
    for el in scene.worldbody:
        world.append(el)
    if scene.equality:
        eq = ET.SubElement(root, "equality")
        for el in scene.equality:
            eq.append(el)
    act = ET.SubElement(root, "actuator")
    for el in r1.robot_actuators(robot):
        act.append(el)
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")


def build_model(
    scene: Scene,
    *,
    robot: r1.RobotConfig,
    physics: PhysicsConfig,
    colliding_links: dict[str, int],
    model_name: str,
) -> mujoco.MjModel:
    """Compile the scene; errors name the model so a bad task scene is easy to find."""
    xml = build_xml(
        scene, robot=robot, physics=physics, colliding_links=colliding_links, model_name=model_name
    )
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        raise ValueError(f"MJCF of {model_name!r} does not compile: {e}") from e
