"""The episode recorder: 10 Hz samples of the robot state and the commanded action, written as one BRS
recording (the raw recorder layout of ``hardware_spec.md`` f) through ``brs_jax.data.write_recording`` —
atomically, in a background thread so that the control loop never waits on the disk.

Flow (the Joy-Con buttons, :mod:`brs_jax.hw.joycon_mapping`): ``start_stop`` starts an episode and stops
it; ``pause`` suspends and resumes sampling; a stopped episode waits for ``save`` or ``discard``.

Differences from the original: samples are taken synchronously with the control loop (every 10th tick), so
an observation and the action recorded with it belong together, and the action is the command the operator
gave (clipped to the limits), not an intermediate interpolation step (``hardware_spec.md`` §11.6).

A file also carries what the reference's ``scripts/post_process.py`` adds to a raw recording —
``obs/odom/base_velocity`` (``lowdim.odom_to_base_velocity``) and ``obs/link_poses/{left_eef,right_eef,head}``
(:func:`brs_jax.r1_kinematics.link_poses`, the same FK) — and, with ``save_rgbd``, the three cameras'
``obs/rgb/*/img`` and ``obs/depth/*/depth`` as the reference recorder's ``save_rgbd``; so the reference's
``scripts/merge_data_files.py`` and training dataset read it without post-processing (do not run
post_process.py on it: its datasets exist already). Without odometry the odometry streams are zeros.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from brs_jax import layout, r1_kinematics
from brs_jax.data import keys, odom_to_base_velocity, write_recording
from brs_jax.hw.robot import ARM_SIDES, JOINT_GROUPS, OdomState, RobotState

IDLE, RECORDING, PAUSED, STOPPED = "idle", "recording", "paused", "stopped"
# A robot without odometry records these (zero velocity, identity orientation, stamp 0).
NO_ODOM = OdomState(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), np.zeros(3), 0.0)


@dataclasses.dataclass(frozen=True)
class Sample:
    state: RobotState
    action: Mapping[str, np.ndarray]
    t: float


def _stamps_rate(stamps: np.ndarray, duration: float) -> float:
    """Updates per second of a stream as the samples saw it: distinct stamps (a repeated, held message does
    not count) over the episode's duration. It cannot exceed the 10 Hz sampling, so it flags streams slower
    than the recorder, which is what matters for the data."""
    return float((len(np.unique(stamps)) - 1) / duration) if duration > 0 else 0.0


def _images(samples: Sequence[Sample]) -> dict[str, np.ndarray]:
    """The three cameras' rgb/depth streams (``save_rgbd``); every sample must have every camera."""
    ep: dict[str, np.ndarray] = {}
    for cam in keys.CAMERAS:
        frames = []
        for i, s in enumerate(samples):
            img = (s.state.images or {}).get(cam)
            if img is None or "rgb" not in img or "depth" not in img:
                raise ValueError(
                    f"save_rgbd: sample {i} has no rgb/depth of the {cam!r} camera (RobotState.images); "
                    "record without save_rgbd or use a robot that provides the camera images"
                )
            frames.append(img)
        ep[keys.rgb_image(cam)] = np.stack([np.asarray(f["rgb"], np.uint8) for f in frames])
        ep[keys.depth_image(cam)] = np.stack([np.asarray(f["depth"], np.float32) for f in frames])
        stamps = np.asarray([float(f.get("stamp", 0.0)) for f in frames], np.float64)
        ep[keys.image_stamp("rgb", cam)] = stamps
        # The real R1's depth comes on its own topic with its own stamp; a rendered pair shares one.
        ep[keys.image_stamp("depth", cam)] = np.asarray(
            [float(f.get("depth_stamp", f.get("stamp", 0.0))) for f in frames], np.float64
        )
        if ep[keys.rgb_image(cam)].ndim != 4 or ep[keys.rgb_image(cam)].shape[-1] != 3:
            raise ValueError(f"{cam} rgb images must be (H, W, 3), got {ep[keys.rgb_image(cam)].shape[1:]}")
        if ep[keys.depth_image(cam)].shape[:3] != ep[keys.rgb_image(cam)].shape[:3]:
            raise ValueError(
                f"{cam} depth images must be (H, W) like its rgb, got {ep[keys.depth_image(cam)].shape[1:]}"
            )
    return ep


def build_episode(
    samples: Sequence[Sample], *, save_rgbd: bool = False
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Samples → (datasets keyed by HDF5 path, root attributes) in the raw recorder layout, with the
    post-processed base velocity and link poses (and the camera images with ``save_rgbd``)."""
    if not samples:
        raise ValueError("an episode needs at least one sample")
    ep: dict[str, np.ndarray] = {}
    for g in JOINT_GROUPS:
        js = [s.state.joints[g] for s in samples]
        ep[keys.joint_state(g, "joint_position")] = np.stack([j.position for j in js]).astype(np.float64)
        ep[keys.joint_state(g, "joint_velocity")] = np.stack([j.velocity for j in js]).astype(np.float64)
        ep[keys.joint_state(g, "joint_effort")] = np.stack([j.effort for j in js]).astype(np.float64)
        ep[keys.joint_state(g, "seq")] = np.asarray([j.seq for j in js], np.int64)
        ep[keys.joint_state(g, "stamp")] = np.asarray([j.stamp for j in js], np.float64)
    for side in ARM_SIDES:
        gs = [s.state.grippers[side] for s in samples]
        name = f"{side}_gripper"
        for field in ("position", "velocity", "effort"):
            ep[keys.gripper_state(name, f"gripper_{field}")] = np.asarray(
                [getattr(g, field) for g in gs], np.float64
            )
        ep[keys.gripper_state(name, "seq")] = np.asarray([g.seq for g in gs], np.int64)
        ep[keys.gripper_state(name, "stamp")] = np.asarray([g.stamp for g in gs], np.float64)
    odoms = [s.state.odom if s.state.odom is not None else NO_ODOM for s in samples]
    ep[keys.ODOM_POSITION] = np.stack([o.position for o in odoms]).astype(np.float64)
    ep[keys.ODOM_ORIENTATION] = np.stack([o.orientation for o in odoms]).astype(np.float64)
    ep[keys.ODOM_LINEAR_VELOCITY] = np.stack([o.linear_velocity for o in odoms]).astype(np.float64)
    ep[keys.ODOM_ANGULAR_VELOCITY] = np.stack([o.angular_velocity for o in odoms]).astype(np.float64)
    ep[keys.ODOM_STAMP] = np.asarray([o.stamp for o in odoms], np.float64)
    ep[keys.ODOM_BASE_VELOCITY] = odom_to_base_velocity(
        ep[keys.ODOM_LINEAR_VELOCITY], ep[keys.ODOM_ANGULAR_VELOCITY]
    )
    poses = r1_kinematics.link_poses({g: ep[keys.joint_state(g)] for g in JOINT_GROUPS})
    for name in keys.LINK_POSE_NAMES:
        ep[keys.link_pose(name)] = poses[name]
    if save_rgbd:
        ep.update(_images(samples))
    clouds = [s.state.pointcloud for s in samples]
    if all(c is not None for c in clouds):
        n_max = max(len(c["xyz"]) for c in clouds)
        xyz = np.zeros((len(clouds), n_max, 3), np.float32)
        rgb = np.zeros((len(clouds), n_max, 3), np.uint8)
        mask = np.zeros((len(clouds), n_max), bool)
        for i, c in enumerate(clouds):
            n = len(c["xyz"])
            xyz[i, :n], rgb[i, :n], mask[i, :n] = c["xyz"], c["rgb"], True
        ep[keys.PCD_XYZ], ep[keys.PCD_RGB], ep[keys.PCD_MASK] = xyz, rgb, mask
    if all(s.state.goal is not None for s in samples):
        ep[keys.GOAL] = np.stack([s.state.goal for s in samples]).astype(np.float32)
    for k in layout.ACTION_KEYS:
        ep[keys.ACTION[k]] = np.stack([np.asarray(s.action[k], np.float64) for s in samples])

    duration = samples[-1].t - samples[0].t
    attrs: dict[str, Any] = {
        keys.ATTR_COLLECTED_TIME: datetime.datetime.now().strftime("%Y-%m-%d-%H-%M-%S"),
        keys.ATTR_HORIZON: len(samples),
        keys.ATTR_RECORDING_FREQ: (len(samples) - 1) / duration if duration > 0 else 0.0,
    }
    for g in JOINT_GROUPS:
        attrs[f"{keys.ATTR_OBS_FREQ_PREFIX}joint_state_{g}"] = _stamps_rate(
            ep[keys.joint_state(g, "stamp")], duration
        )
    for side in ARM_SIDES:
        stamps = ep[keys.gripper_state(f"{side}_gripper", "stamp")]
        attrs[f"{keys.ATTR_OBS_FREQ_PREFIX}gripper_state_{side}_gripper"] = _stamps_rate(stamps, duration)
    attrs[f"{keys.ATTR_OBS_FREQ_PREFIX}odom"] = _stamps_rate(ep[keys.ODOM_STAMP], duration)
    if keys.PCD_XYZ in ep:
        pcd_stamps = np.asarray([c["stamp"] for c in clouds if "stamp" in c], np.float64)
        attrs[f"{keys.ATTR_OBS_FREQ_PREFIX}pcd_fused"] = _stamps_rate(pcd_stamps, duration)
    if save_rgbd:
        for cam in keys.CAMERAS:
            for kind in ("rgb", "depth"):
                rate = _stamps_rate(ep[keys.image_stamp(kind, cam)], duration)
                attrs[f"{keys.ATTR_OBS_FREQ_PREFIX}{kind}_{cam}"] = rate
    return ep, attrs


class Recorder:
    """Collects samples into episodes and saves them under ``folder`` as
    ``collected_data-YYYY-MM-DD-HH-MM-SS.h5`` (the original's names)."""

    def __init__(
        self,
        folder: str,
        *,
        extra_attrs: Mapping[str, Any] | None = None,
        save_rgbd: bool = False,
        writer: Callable[..., None] = write_recording,
        clock: Callable[[], float] | None = None,
    ) -> None:
        import time

        self.folder = folder
        self.save_rgbd = save_rgbd
        self.extra_attrs = dict(extra_attrs or {})
        self._writer = writer
        self._clock = clock or time.monotonic
        self.status = IDLE
        self._samples: list[Sample] = []
        self._threads: list[threading.Thread] = []
        self.saved: list[str] = []
        self._reserved: set[str] = set()
        self.errors: list[str] = []
        self.discarded = 0
        self.message = "ready: A starts an episode"

    @property
    def length(self) -> int:
        return len(self._samples)

    def handle(self, event: str) -> None:
        """A button event: ``start_stop``, ``pause``, ``save`` or ``discard``."""
        if event == "start_stop":
            if self.status in (RECORDING, PAUSED):
                self.status = STOPPED
                self.message = f"stopped after {self.length} samples: Y saves, X discards"
            elif self.status == STOPPED:
                self.message = "save (Y) or discard (X) the last episode first"
            else:
                self._samples = []
                self.status = RECORDING
                self.message = "recording"
        elif event == "pause":
            if self.status == RECORDING:
                self.status, self.message = PAUSED, "paused: B resumes"
            elif self.status == PAUSED:
                self.status, self.message = RECORDING, "recording"
        elif event == "save" and self.status == STOPPED:
            self.save()
        elif event == "discard" and self.status == STOPPED:
            self._samples = []
            self.status = IDLE
            self.discarded += 1
            self.message = "discarded: A starts an episode"

    def sample(self, state: RobotState, action: Mapping[str, np.ndarray]) -> None:
        """Append one 10 Hz sample while recording (ignored otherwise)."""
        if self.status == RECORDING:
            self._samples.append(Sample(state, dict(action), self._clock()))

    def pause(self) -> None:
        """Suspend sampling (a fault); the operator resumes with B."""
        if self.status == RECORDING:
            self.status, self.message = PAUSED, "paused by a fault: B resumes"

    def save(self) -> str:
        """Write the stopped episode in the background; returns the path it will have."""
        samples, self._samples = self._samples, []
        self.status = IDLE
        os.makedirs(self.folder, exist_ok=True)
        stamp = datetime.datetime.now().strftime("%Y-%m-%d-%H-%M-%S")
        path = os.path.join(self.folder, f"collected_data-{stamp}.h5")
        k = 1
        while os.path.exists(path) or path in self._reserved:
            path = os.path.join(self.folder, f"collected_data-{stamp}-{k}.h5")
            k += 1
        self._reserved.add(path)
        t = threading.Thread(target=self._write, args=(path, samples), name="recorder-save", daemon=False)
        self._threads.append(t)
        t.start()
        self.message = f"saving {len(samples)} samples to {path}"
        return path

    def _write(self, path: str, samples: list[Sample]) -> None:
        try:
            episode, attrs = build_episode(samples, save_rgbd=self.save_rgbd)
            self._writer(path, episode, attrs={**attrs, **self.extra_attrs})
            self.saved.append(path)
            self.message = f"saved {path} ({len(samples)} samples): A starts an episode"
        except Exception as e:  # reported on the status line; the temp file never becomes `path`
            self.errors.append(f"{path}: {e}")
            self.message = f"SAVE FAILED {path}: {e}"

    def wait(self, timeout: float | None = None) -> None:
        """Wait for background saves (call before exiting)."""
        for t in self._threads:
            t.join(timeout)
        self._threads = [t for t in self._threads if t.is_alive()]
