"""Whole-body teleoperation: JoyLo + Joy-Cons (or a keyboard/gamepad) → the R1 at 100 Hz, the recorder at
10 Hz. ``python -m brs_jax.hw.teleop --robot sim|real`` (``--help`` explains every flag).

Each 100 Hz iteration: the newest JoyLo reading and Joy-Con reports → the whole-body mapping →
``R1Interface.control`` → the robot's measured arms to the bilateral current law → a recorder sample on each
10 Hz deadline → button events. JoyLo's bus runs on its own thread at 500 Hz (``joylo.BilateralLoop``: one
sync read and one write of currents per iteration); without it (``JoyLoJoyCons(loop=None)``) the read and
the write happen once per iteration. States: ``engaging`` (arms are not commanded until JoyLo is within
``engage_tolerance`` of the robot's arms; in bilateral mode the currents pull it there), ``tracking``,
``fault`` (a JoyLo bus fault: currents already zeroed, the base is stopped in the same iteration, arms hold,
recording pauses; the bus is re-initialised every ``recover_every_s`` and tracking resumes via engaging),
and ``estop`` (HOME/CAPTURE, or Backspace on the keyboard: ``R1Interface.estop`` zeroes the base and holds
the arms in that iteration; recording pauses; + releases it into engaging). Stale Joy-Con reports (a
dropped Bluetooth link) stop the base.

A robot whose arm joint states carry no velocities (the HDAS message allows an empty ``velocity``) gets
them differentiated from the positions for the damping term, and one warning says so; a robot without
odometry is teleoperated with one warning, and its recording has zero base velocity.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import re
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from brs_jax import layout
from brs_jax.data import keys
from brs_jax.hw.fallback_input import GamepadDevice, KeyboardDevice
from brs_jax.hw.joycon import AXES, JoyConDevice, StickCalibration, StickFilter, calibrate_axis
from brs_jax.hw.joycon_mapping import JoyConInput, MappingConfig, WholeBodyMapping
from brs_jax.hw.joylo import BilateralLoop, JoyLoArms, JoyLoFault
from brs_jax.hw.looping import RateLoop
from brs_jax.hw.operator_device import OperatorDevice, OperatorInput
from brs_jax.hw.recorder import RECORDING, Recorder
from brs_jax.hw.robot import ARM_SIDES, R1Interface, RobotState, SafetyConfig

ENGAGING, TRACKING, FAULT, ESTOP = "engaging", "tracking", "fault", "estop"
log = logging.getLogger(__name__)
_DEFAULT_MAPPING = MappingConfig()
DEFAULT_CONFIG_DIR = os.path.join(os.path.expanduser("~"), ".config", "brs_jax")


@dataclasses.dataclass(frozen=True)
class TeleopConfig:
    hz: float = layout.CONTROL_HZ
    record_hz: float = layout.POLICY_HZ  # recorder samples per second (on the clock, not per iteration)
    arm_smoothing: float = 0.95  # the original's EMA weight of the newest JoyLo angles
    engage_tolerance: float = 0.3  # rad per joint between JoyLo and the robot's arms to start tracking
    recover_every_s: float = 0.5
    status_every_s: float = 0.2


class JoyLoJoyCons:
    """The BRS operator station: JoyLo arms (optional) + the two Joy-Cons. With ``loop`` (a
    :class:`BilateralLoop` over ``joylo``, started here) JoyLo's bus runs on its own thread."""

    def __init__(
        self,
        joylo: JoyLoArms | None,
        joycons: Mapping[str, JoyConDevice],
        calibration: StickCalibration,
        *,
        loop: BilateralLoop | None = None,
        deadzone_margin: float = 0.1,
        stale_s: float = 0.2,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.joylo = joylo
        self.loop = loop.start() if loop is not None else None
        self.joycons = joycons
        self.calibration = calibration
        self.margin = deadzone_margin
        self.stale_s = stale_s
        self._clock = clock
        self._filter = StickFilter()
        self.report_age_ms = 0.0

    def poll(self) -> OperatorInput:
        reading = None
        if self.loop is not None:
            reading = self.loop.latest()
        elif self.joylo is not None:
            reading = self.joylo.read()
        now = self._clock()
        inputs, fresh, ages = {}, True, []
        for side in ARM_SIDES:
            latest = self.joycons[side].latest()
            if latest is None:
                inputs[side], fresh = JoyConInput(), False
                continue
            t, report = latest
            ages.append(now - t)
            fresh &= now - t <= self.stale_s
            stick = self.calibration.normalize(side, self._filter(side, report.sticks[side]), self.margin)
            inputs[side] = JoyConInput(stick, report.buttons)
        self.report_age_ms = 1e3 * max(ages, default=0.0)
        arms = {s: reading.command(s) for s in ARM_SIDES} if reading is not None else None
        return OperatorInput(inputs["left"], inputs["right"], arms, reading, fresh)

    def feedback(
        self, inp: OperatorInput, q_robot: Mapping[str, np.ndarray], qd_robot: Mapping[str, np.ndarray]
    ) -> None:
        if self.loop is not None:
            self.loop.set_robot(q_robot, qd_robot)
        elif self.joylo is not None and self.joylo.mode == "bilateral" and inp.reading is not None:
            self.joylo.apply_bilateral(inp.reading, q_robot, qd_robot)

    def reset(self, q_arms: Mapping[str, np.ndarray]) -> None:
        pass

    def recover(self) -> None:
        if self.loop is not None:
            self.loop.stop()
        if self.joylo is not None:
            self.joylo.recover()
        if self.loop is not None:
            self.loop.start()

    def close(self) -> None:
        if self.loop is not None:
            self.loop.stop()
        for dev in self.joycons.values():
            dev.close()
        if self.joylo is not None:
            self.joylo.close()


class ArmVelocity:
    """The robot's arm velocities for the bilateral damping term: as the joint states report them, or —
    for a side whose states carry none — differentiated from successive positions over their header stamps
    (the clock when stamps are missing), held between updates; zero until two positions were seen."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._prev: dict[str, tuple[np.ndarray, float]] = {}
        self._vel = {s: np.zeros(6) for s in ARM_SIDES}
        self.differentiated: set[str] = set()

    def __call__(self, state: RobotState, q: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = {}
        for side in ARM_SIDES:
            js = state.joints[f"{side}_arm"]
            reported = np.asarray(js.velocity, np.float64)[:6]
            if reported.shape == (6,) and np.all(np.isfinite(reported)):
                out[side] = reported
                continue
            self.differentiated.add(side)
            t = float(js.stamp) if js.stamp > 0 else self._clock()
            prev = self._prev.get(side)
            if prev is None or t > prev[1]:
                if prev is not None:
                    self._vel[side] = (q[side] - prev[0]) / (t - prev[1])
                self._prev[side] = (np.asarray(q[side], np.float64).copy(), t)
            out[side] = self._vel[side]
        return out


class Teleop:
    """The control loop; :meth:`step` is one iteration (tests call it directly), :meth:`run` paces it."""

    def __init__(
        self,
        robot: R1Interface,
        device: OperatorDevice,
        recorder: Recorder | None = None,
        config: TeleopConfig = TeleopConfig(),
        mapping: MappingConfig = _DEFAULT_MAPPING,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.robot = robot
        self.device = device
        self.recorder = recorder
        self.cfg = config
        self.mapping = WholeBodyMapping(mapping)
        self._clock = clock
        self.dt = 1.0 / config.hz
        self.mode = ENGAGING
        self.fault = ""
        self.iterations = 0
        self.faults = 0
        self._arms: dict[str, np.ndarray] | None = None
        self._last_recover = -np.inf
        self._next_sample = -np.inf
        self.loop: RateLoop | None = None
        self.quit = False
        self._arm_velocity = ArmVelocity(clock)
        self.warnings: list[str] = []  # each said once (also logged)

    def warn_once(self, message: str) -> None:
        if message not in self.warnings:
            self.warnings.append(message)
            log.warning(message)

    def _check_state(self, state: RobotState) -> None:
        if state.odom is None:
            self.warn_once(
                "no odometry from the robot (/camera/odom/sample): teleoperating without it, the recorded "
                "base velocity is zero"
            )
        if self._arm_velocity.differentiated:
            self.warn_once(
                f"the robot's {' and '.join(sorted(self._arm_velocity.differentiated))} arm joint states carry "
                "no velocities: the bilateral damping term uses velocities differentiated from positions"
            )

    def _check_images(self, state: RobotState) -> None:
        """Said once: an episode being recorded with save_rgbd lacks a camera, so it will not save."""
        rec = self.recorder
        if rec is None or not rec.save_rgbd or rec.status != RECORDING:
            return
        missing = [c for c in keys.CAMERAS if c not in (state.images or {})]
        if missing:
            self.warn_once(
                f"recording with save_rgbd, but the robot gives no rgb/depth images of the {', '.join(missing)} "
                "camera(s): this episode cannot be saved (are the ZED image topics published? docs/hardware.md)"
            )

    def begin(self) -> None:
        """Start from the robot's measured pose (call after the robot has homed)."""
        self._check_state(self.robot.state())
        q = self.robot.last_joint_position
        strokes = self.robot.last_gripper_state
        # Keep each gripper as it is (a held object stays held): closed when the stroke is at most half.
        closed = {s: float(strokes[s].position <= layout.GRIPPER_HALF_STROKE) for s in ARM_SIDES}
        self.mapping.reset(q["torso"], closed)
        self.device.reset({s: q[f"{s}_arm"] for s in ARM_SIDES})
        self.mode = ENGAGING

    def step(self) -> None:
        self.iterations += 1
        if self.mode == FAULT:
            self._try_recover()
            self.robot.control()  # feeds the watchdog; the base stays stopped until a zero stick re-arms it
            return
        try:
            inp = self.device.poll()
        except JoyLoFault as e:
            return self._enter_fault(e)
        self.quit = inp.quit
        cmd = self.mapping.step(inp.left, inp.right, self.dt)
        if cmd.estop and self.mode != ESTOP:
            self.robot.estop()  # base zero and arms held, sent in this iteration
            self.mode = ESTOP
            if self.recorder is not None:
                self.recorder.pause()
        elif cmd.release and self.mode == ESTOP:
            self.robot.release_estop()
            self.mode = ENGAGING
        state = self.robot.state()
        q_robot = self.robot.last_joint_position
        arms_robot = {s: q_robot[f"{s}_arm"] for s in ARM_SIDES}
        qd_arms = self._arm_velocity(state, arms_robot)
        self._check_state(state)
        if self.mode == ENGAGING and self._aligned(inp, arms_robot):
            self.mode = TRACKING
            self._arms = None
        base = cmd.base if inp.fresh else np.zeros(3)
        if self.mode == TRACKING:
            arm_cmd = self._smooth(inp.arms)
            action = self.robot.control(arm_cmd, cmd.grippers, cmd.torso, base)
        else:  # engaging: nothing moves; the bilateral currents pull JoyLo toward the robot
            action = self.robot.control()
        try:
            self.device.feedback(inp, arms_robot, qd_arms)
        except JoyLoFault as e:
            return self._enter_fault(e)
        if self.recorder is not None:
            for event in sorted(cmd.events):
                self.recorder.handle(event)
            now = self._clock()
            if now >= self._next_sample:
                # Drift-free 10 Hz deadlines; after a stall, resume on the grid instead of bursting.
                period = 1.0 / self.cfg.record_hz
                self._next_sample = max(self._next_sample + period, now - now % period)
                if self.mode == TRACKING:
                    sample = self.robot.state()
                    self._check_images(sample)
                    self.recorder.sample(sample, action)

    def _aligned(self, inp: OperatorInput, arms_robot: Mapping[str, np.ndarray]) -> bool:
        if inp.arms is None:
            return True
        return all(np.max(np.abs(inp.arms[s] - arms_robot[s])) < self.cfg.engage_tolerance for s in ARM_SIDES)

    def _smooth(self, arms: Mapping[str, np.ndarray] | None) -> dict[str, np.ndarray] | None:
        if arms is None:
            return None
        a = self.cfg.arm_smoothing
        if self._arms is None:
            self._arms = {s: np.asarray(arms[s], float).copy() for s in ARM_SIDES}
        else:
            self._arms = {s: a * np.asarray(arms[s]) + (1 - a) * self._arms[s] for s in ARM_SIDES}
        return self._arms

    def _enter_fault(self, e: JoyLoFault) -> None:
        # Same iteration: the currents are already zero (JoyLoArms did that); now the base.
        self.robot.stop_mobile_base()
        self.mode = FAULT
        self.fault = str(e)
        self.faults += 1
        self._last_recover = self._clock()
        if self.recorder is not None:
            self.recorder.pause()

    def _try_recover(self) -> None:
        now = self._clock()
        if now - self._last_recover < self.cfg.recover_every_s:
            return
        self._last_recover = now
        try:
            self.device.recover()
        except JoyLoFault as e:
            self.fault = str(e)
            return
        self.fault = ""
        self.mode = ENGAGING

    def status_line(self) -> str:
        hz = self.loop.achieved_hz() if self.loop else 0.0
        work = self.loop.work_ms() if self.loop else 0.0
        age = getattr(self.device, "report_age_ms", 0.0)
        rec = self.recorder
        rec_text = f"rec {rec.status} {rec.length:4d}  {rec.message}" if rec is not None else "rec off"
        fault = f"  FAULT: {self.fault}" if self.mode == FAULT else ""
        bilateral = getattr(self.device, "loop", None)
        joylo = f"  joylo {bilateral.achieved_hz:4.0f} Hz" if bilateral is not None else ""
        return (f"{hz:5.1f}/{self.cfg.hz:.0f} Hz  loop {work:4.1f} ms  input age {age:4.0f} ms{joylo}  "
                f"[{self.mode}]  {rec_text}{fault}")  # fmt: skip

    def run(
        self,
        *,
        duration: float | None = None,
        stop: threading.Event | None = None,
        status: Callable[[str], None] | None = None,
    ) -> None:
        """Paced iterations until ``duration`` passes, ``stop`` is set, or the operator quits."""
        self.loop = RateLoop(self.cfg.hz, clock=self._clock)
        t0 = last_status = self._clock()
        while not self.quit and not (stop is not None and stop.is_set()):
            if duration is not None and self._clock() - t0 >= duration:
                break
            self.step()
            if self.robot.tick_error is not None:
                raise RuntimeError("the robot interface stopped ticking") from self.robot.tick_error
            if status is not None and self._clock() - last_status >= self.cfg.status_every_s:
                status(self.status_line())
                last_status = self._clock()
            self.loop.sleep()


def _terminal_status(line: str) -> None:
    width = 160
    sys.stderr.write("\r" + line[:width].ljust(width))
    sys.stderr.flush()


# --- command line -----------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m brs_jax.hw.teleop",
        description="Teleoperate the R1 (simulated or real) with JoyLo + Joy-Cons, or a keyboard/gamepad "
        "(simulated R1 only), and record BRS episodes (A start/stop, B pause, Y save, X discard).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--robot",
        choices=("sim", "real"),
        default="sim",
        help="the simulated R1 (MuJoCo, real time) or the real one over rosbridge",
    )
    p.add_argument("--task", default="wipe_table", help="simulated task (brs_jax.sim.TASKS) for --robot sim")
    p.add_argument("--seed", type=int, default=0, help="randomisation seed of the simulated task")
    p.add_argument(
        "--rosbridge",
        default="ws://10.0.0.20:9090",
        help="rosbridge websocket on the robot's Jetson, for --robot real",
    )
    p.add_argument(
        "--input",
        choices=("joylo", "keyboard", "gamepad"),
        default="joylo",
        help="operator device: JoyLo + Joy-Cons, or a fallback for the simulated R1",
    )
    p.add_argument("--no-joylo", action="store_true", help="Joy-Cons only: arms hold their pose")
    p.add_argument("--joylo-port", default="/dev/tty_joylo", help="U2D2 serial device (udev alias)")
    p.add_argument(
        "--joylo-mode",
        choices=("passive", "bilateral"),
        default="bilateral",
        help="passive: torque off, JoyLo only reads; bilateral: the robot's arm pose is felt",
    )
    p.add_argument(
        "--joylo-hz",
        type=float,
        default=500.0,
        help="rate of JoyLo's own bus thread (one sync read + one current write per iteration)",
    )
    p.add_argument(
        "--joylo-latency-ms",
        type=float,
        default=1.0,
        help="the U2D2's USB latency timer (sets how fast a lost reply is detected)",
    )
    p.add_argument(
        "--joylo-calibration",
        default=os.path.join(DEFAULT_CONFIG_DIR, "joylo_calibration.json"),
        help="JoyLo calibration file (written by --calibrate-joylo)",
    )
    p.add_argument(
        "--joycon-calibration",
        default=os.path.join(DEFAULT_CONFIG_DIR, "joycon_calibration.json"),
        help="Joy-Con stick calibration (written by --calibrate-joycons; the original's YAML works too)",
    )
    p.add_argument(
        "--calibrate-joylo",
        action="store_true",
        help="hold JoyLo in the neutral pose (arms hanging), record it, save, exit",
    )
    p.add_argument(
        "--calibrate-joycons",
        action="store_true",
        help="sticks at rest for 3 s, then circle them until ENTER; save, exit",
    )
    p.add_argument(
        "--gamepad-device", default="/dev/input/js0", help="Linux joystick device for --input gamepad"
    )
    p.add_argument(
        "--data-folder",
        default=os.path.join("data", "recordings"),
        help="where episodes are saved (collected_data-YYYY-MM-DD-HH-MM-SS.h5)",
    )
    p.add_argument("--no-record", action="store_true", help="teleoperate without the recorder")
    p.add_argument(
        "--save-rgbd",
        action="store_true",
        help="also record the three cameras' rgb and depth (obs/rgb/*, obs/depth/*, as the reference's "
        "save_rgbd): the simulated R1 renders them, the real one's are the ZED image topics (subscribed, "
        "throttled to 10 Hz)",
    )
    p.add_argument(
        "--rgbd-size",
        default="320x180",
        help="WIDTHxHEIGHT of the simulated cameras' images for --save-rgbd (the real R1 records the ZED "
        "driver's resolution)",
    )
    p.add_argument(
        "--home-speed",
        type=float,
        default=SafetyConfig().home_speed,
        help="rad/s of the slow move to the neutral pose before tracking",
    )
    p.add_argument(
        "--engage-tolerance",
        type=float,
        default=TeleopConfig().engage_tolerance,
        help="rad: tracking starts once every JoyLo joint is this close to the robot's",
    )
    p.add_argument(
        "--duration", type=float, default=None, help="stop after this many seconds (default: until quit)"
    )
    return p  # fmt: skip


def _calibrate_joycons(path: str) -> None:
    devs = {s: JoyConDevice(s).open() for s in ARM_SIDES}
    try:
        print("Leave both sticks untouched for 3 s ...")
        idle = _collect(devs, 3.0)
        print("Now circle both sticks to their limits, several times; press ENTER when done.")
        done = threading.Event()
        threading.Thread(target=lambda: (sys.stdin.readline(), done.set()), daemon=True).start()
        sweep = _collect(devs, None, done)
        cal = StickCalibration({
            s: {a: calibrate_axis(idle[s][a], sweep[s][a]) for a in AXES} for s in ARM_SIDES
        })  # fmt: skip
        cal.save(path)
        print(f"saved {path}")
    finally:
        for d in devs.values():
            d.close()


def _collect(
    devs: Mapping[str, JoyConDevice], seconds: float | None, done: threading.Event | None = None
) -> dict[str, dict[str, list[int]]]:
    out = {s: {a: [] for a in AXES} for s in ARM_SIDES}
    t0 = time.monotonic()
    while (seconds is None or time.monotonic() - t0 < seconds) and not (done is not None and done.is_set()):
        for s, d in devs.items():
            latest = d.latest()
            if latest is not None:
                for a, v in zip(AXES, latest[1].sticks[s]):
                    out[s][a].append(v)
        time.sleep(0.015)
    return out


def _open_joylo(args: argparse.Namespace, *, calibrated: bool = True) -> JoyLoArms:
    from brs_jax.hw.dynamixel import DynamixelBus
    from brs_jax.hw.joylo import JoyLoCalibration, JoyLoConfig

    cfg = JoyLoConfig(port=args.joylo_port, latency_ms=args.joylo_latency_ms)
    bus = DynamixelBus(cfg.port, cfg.baudrate, cfg.latency_ms).open()
    cal = JoyLoCalibration.load(args.joylo_calibration) if calibrated else None
    return JoyLoArms(bus, cfg, cal)


def _make_robot(args: argparse.Namespace) -> tuple[R1Interface, dict]:
    safety = SafetyConfig(home_speed=args.home_speed)
    if args.robot == "sim":
        from brs_jax.data.taskspec import task_spec_to_json
        from brs_jax.hw.sim_backend import SimR1Backend

        rgbd = tuple(int(v) for v in args.rgbd_size.lower().split("x")) if args.save_rgbd else None
        backend = SimR1Backend(args.task, seed=args.seed, rgbd=rgbd)
        # Recordings of the simulator carry its TaskSpec, so conversion and training normalise as the env.
        return R1Interface(backend, safety), {keys.ATTR_TASK_SPEC: task_spec_to_json(backend.task_spec)}
    from brs_jax.hw.ros_backend import RosR1Backend

    return R1Interface(RosR1Backend.connect(args.rosbridge, images=args.save_rgbd), safety), {}


def _make_device(args: argparse.Namespace) -> OperatorDevice:
    if args.input == "keyboard":
        return KeyboardDevice()
    if args.input == "gamepad":
        return GamepadDevice(args.gamepad_device)
    calibration = StickCalibration.load(args.joycon_calibration)
    joylo = None
    if not args.no_joylo:
        joylo = _open_joylo(args)
        joylo.connect(args.joylo_mode)
    joycons = {s: JoyConDevice(s).open() for s in ARM_SIDES}
    loop = BilateralLoop(joylo, args.joylo_hz) if joylo is not None else None
    return JoyLoJoyCons(joylo, joycons, calibration, loop=loop)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.calibrate_joylo:
        arms = _open_joylo(args, calibrated=False)
        try:
            arms.connect("passive")
            input("Hold JoyLo in the neutral pose (arms hanging by the sides) and press ENTER ...")
            arms.calibrate().save(args.joylo_calibration)
            print(f"saved {args.joylo_calibration}")
        finally:
            arms.close()
        return 0
    if args.calibrate_joycons:
        _calibrate_joycons(args.joycon_calibration)
        return 0
    if args.robot == "real" and args.input != "joylo":
        print("the keyboard/gamepad fallback drives the simulated R1 only (--robot sim)", file=sys.stderr)
        return 2
    if args.save_rgbd and not re.fullmatch(r"\d+x\d+", args.rgbd_size.lower()):
        print(f"--rgbd-size must be WIDTHxHEIGHT, e.g. 320x180, got {args.rgbd_size!r}", file=sys.stderr)
        return 2
    device = _make_device(args)
    robot, attrs = _make_robot(args)
    recorder = None
    if not args.no_record:
        recorder = Recorder(args.data_folder, extra_attrs=attrs, save_rgbd=args.save_rgbd)
    teleop = Teleop(robot, device, recorder, TeleopConfig(engage_tolerance=args.engage_tolerance))
    try:
        robot.start()
        print("moving slowly to the neutral pose ...", file=sys.stderr)
        while not robot.wait_homed(0.5):
            if robot.tick_error is not None:
                raise RuntimeError("robot interface failed while homing") from robot.tick_error
        teleop.begin()
        teleop.run(duration=args.duration, status=_terminal_status)
    except KeyboardInterrupt:
        pass
    finally:
        print(file=sys.stderr)
        robot.close()
        device.close()
        if recorder is not None:
            recorder.wait()
            for path in recorder.saved:
                print(f"saved {path}", file=sys.stderr)
            for err in recorder.errors:
                print(f"ERROR {err}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
