"""A kinematic stand-in for the R1 in unit tests of the interface and the loop: joints sit exactly at the
last command, every command is recorded; plus a hand-advanced clock."""

from __future__ import annotations

import numpy as np

from brs_jax.hw.robot import Command, GripperState, JointGroupState, OdomState, RobotState


class KinematicRobot:
    """Joints sit exactly at the last command; records every command."""

    def __init__(self, start: dict[str, np.ndarray]) -> None:
        self.q = {g: np.asarray(v, float) for g, v in start.items()}
        self.sent: list[Command] = []
        self.connected = True
        self.closed = False

    def send(self, command: Command) -> None:
        self.sent.append(command)
        self.q = {g: v.copy() for g, v in command.joints.items()}

    def state(self) -> RobotState:
        joints = {g: JointGroupState(v, np.zeros_like(v), np.zeros_like(v)) for g, v in self.q.items()}
        grip = {s: GripperState(90.0) for s in ("left", "right")}
        odom = OdomState(np.zeros(3), np.array([0, 0, 0, 1.0]), np.zeros(3), np.zeros(3))
        return RobotState(joints, grip, odom, np.zeros(3))

    def close(self) -> None:
        self.closed = True


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


START = {"left_arm": np.array([0.5, 1.0, -1.0, 0.3, 0.0, 0.2]), "right_arm": np.array([-0.5, 1.0, -1.0, 0, 0, 0]),
         "torso": np.array([0.2, -0.3, 0.0, 0.1])}  # fmt: skip
