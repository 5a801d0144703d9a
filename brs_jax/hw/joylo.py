"""JoyLo: two 6-DoF Dynamixel puppet arms, joint-space 1:1 with the R1 arms (``hardware_spec.md`` a).

16 XL330 on one bus. Per arm, joints 1 and 2 are pairs of back-to-back motors (master + slave, the slave in
reverse drive mode so one command turns both the same way); joints 3–6 have one motor each. The mapping is
``q_R1 = q_reset + sign · Δticks · π/2048``.

Fixed pitfalls of the original:
* **Calibration survives wraps and restarts.** It stores each master's single-turn reading at the neutral
  pose. At start-up the relative angle is taken modulo one turn inside a window centred on that joint's R1
  range (every range spans less than a turn), so a power cycle, a torque toggle that re-wraps Present
  Position into 0–4095, or a multi-turn count all give the same angle; afterwards angles are tracked
  incrementally, so even an excursion far past a limit never jumps to the other end.
* **A joint-limit excursion clamps and the loop lives on.** Commands are clipped to the R1 limits and the
  excursion is reported; in bilateral mode the robot's (in-limit) pose pulls JoyLo back like a wall.
* **Faults end safe.** Any failed transaction writes zero goal currents to every motor (broadcast, so it
  reaches motors that cannot reply) and raises :class:`JoyLoFault` for the caller to stop the base.
* **The current loop runs at the bus's pace.** :class:`BilateralLoop` reads JoyLo and writes the bilateral
  currents on its own thread (500 Hz by default; the paper reports 400–500 Hz), against the newest robot arm
  state the 100 Hz teleop loop hands it; the teleop loop takes the newest reading from it. The original
  read and wrote once per 100 Hz control iteration.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import threading
from collections.abc import Callable, Mapping
from typing import Literal, TypeVar

import numpy as np

from brs_jax import layout
from brs_jax.atomic import atomic_open
from brs_jax.hw import dynamixel as dxl
from brs_jax.hw.looping import PeriodicThread, ThreadOwner

TICKS_PER_RAD = 2048.0 / math.pi
VEL_UNIT_RAD_S = dxl.VELOCITY_UNIT_RPM * 2.0 * math.pi / 60.0  # 0.02398 rad/s per Present Velocity unit
SIDES = ("left", "right")
# Motor id offsets within an arm's block of 8: (master, slave) for the coupled joints 1–2, then 3–6.
ARM_MOTORS: tuple[tuple[int, ...], ...] = ((0, 1), (2, 3), (4,), (5,), (6,), (7,))
CALIBRATION_FORMAT = "brs_jax.joylo_calibration"
_ARM_LOW = np.asarray(layout.ARM_LOW)
_ARM_HIGH = np.asarray(layout.ARM_HIGH)


Mode = Literal["passive", "bilateral"]
T = TypeVar("T")


class JoyLoFault(RuntimeError):
    """The JoyLo bus failed; zero goal currents were already sent. ``cause`` is the :class:`BusError`."""

    def __init__(self, message: str, cause: dxl.BusError | None = None) -> None:
        super().__init__(message)
        self.cause = cause


class CalibrationError(ValueError):
    """A missing or malformed JoyLo calibration file."""


@dataclasses.dataclass(frozen=True)
class JoyLoConfig:
    """Wiring, mapping and bilateral gains. Defaults are the released BRS values."""

    port: str = "/dev/tty_joylo"
    baudrate: int = 3_000_000
    latency_ms: float = 1.0  # the U2D2 udev rule sets latency_timer=1
    left_first_id: int = 0
    right_first_id: int = 8
    left_signs: tuple[int, ...] = (-1, -1, 1, 1, 1, 1)
    right_signs: tuple[int, ...] = (-1, -1, 1, 1, -1, 1)
    left_reset: tuple[float, ...] = layout.NEUTRAL_LEFT_ARM
    right_reset: tuple[float, ...] = layout.NEUTRAL_RIGHT_ARM
    kp: float = 0.5  # mA per tick of position error (≈ 326 mA/rad), paper appendix
    kd: float = 0.01  # mA per 0.229 rpm of velocity error (≈ 0.42 mA/(rad/s))
    current_limit_ma: int | None = None  # None: each motor's own Current Limit (address 38)

    def first_id(self, side: str) -> int:
        return self.left_first_id if side == "left" else self.right_first_id

    def signs(self, side: str) -> np.ndarray:
        return np.asarray(self.left_signs if side == "left" else self.right_signs, np.float64)

    def reset(self, side: str) -> np.ndarray:
        return np.asarray(self.left_reset if side == "left" else self.right_reset, np.float64)

    def masters(self, side: str) -> list[int]:
        return [self.first_id(side) + m[0] for m in ARM_MOTORS]

    def motors(self, side: str) -> list[int]:
        """All 8 ids of one arm; the ``ids()`` order is left arm then right arm."""
        return [self.first_id(side) + i for m in ARM_MOTORS for i in m]

    def slaves(self, side: str) -> list[int]:
        return [self.first_id(side) + m[1] for m in ARM_MOTORS if len(m) > 1]

    def ids(self) -> list[int]:
        return self.motors("left") + self.motors("right")


# --- pure mapping -----------------------------------------------------------------------------------
def _wrap_ticks(x: np.ndarray) -> np.ndarray:
    """Into [-2048, 2048)."""
    return np.mod(x + 2048, 4096) - 2048


def window_centers(signs: np.ndarray, q_reset: np.ndarray) -> np.ndarray:
    """Centre (ticks from the neutral reading) of each joint's R1 range: the unwrap window's middle.
    ``signs``/``q_reset`` hold 6 joints per arm (one or both arms)."""
    reps = len(signs) // 6
    a = signs * (np.tile(_ARM_LOW, reps) - q_reset) * TICKS_PER_RAD
    b = signs * (np.tile(_ARM_HIGH, reps) - q_reset) * TICKS_PER_RAD
    return 0.5 * (a + b)


def initial_relative_ticks(raw: np.ndarray, zero: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Ticks from the neutral pose, from one reading of any turn count: the value of ``raw − zero`` modulo
    4096 that lies within half a turn of the joint's range centre."""
    return _wrap_ticks(raw - zero - centers) + centers


def tracked_relative_ticks(prev_rel: np.ndarray, raw: np.ndarray, zero: np.ndarray) -> np.ndarray:
    """Continue ``prev_rel`` by the motion since the last reading (< half a turn per cycle), so that turn
    jumps of Present Position (torque toggles, reboots) and excursions far past a limit never jump."""
    return prev_rel + _wrap_ticks(raw - zero - prev_rel)


def bilateral_currents(
    q_joylo: np.ndarray,
    qd_joylo: np.ndarray,
    q_robot: np.ndarray,
    qd_robot: np.ndarray,
    signs: np.ndarray,
    kp: float,
    kd: float,
    limit_ma: np.ndarray,
) -> np.ndarray:
    """Goal currents (mA, int, per master motor) of τ = Kp (q_robot − q_JoyLo) + Kd (q̇_robot − q̇_JoyLo).

    In motor units, as the gains are given: position error in ticks, velocity error in 0.229 rpm units;
    ``sign`` maps R1 joint directions to motor directions. Clipped to ±``limit_ma`` and truncated to int.
    """
    pos_err_ticks = signs * (np.asarray(q_robot) - q_joylo) * TICKS_PER_RAD
    vel_err_units = signs * (np.asarray(qd_robot) - qd_joylo) / VEL_UNIT_RAD_S
    current = kp * pos_err_ticks + kd * vel_err_units
    return np.trunc(np.clip(current, -limit_ma, limit_ma)).astype(np.int64)


# --- calibration ------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class JoyLoCalibration:
    """Single-turn Present Position (0–4095) of each master motor with JoyLo held in the neutral pose."""

    zero_ticks: Mapping[int, int]
    created: str = ""

    def zeros(self, ids: list[int]) -> np.ndarray:
        missing = [i for i in ids if i not in self.zero_ticks]
        if missing:
            raise CalibrationError(
                f"JoyLo calibration has no zero for motor ids {missing}; recalibrate "
                "(python -m brs_jax.hw.teleop --calibrate-joylo)"
            )
        return np.asarray([self.zero_ticks[i] for i in ids], np.float64)

    def save(self, path: str) -> None:
        """Atomic (temp file + rename)."""
        doc = {
            "format": CALIBRATION_FORMAT,
            "version": 1,
            "created": self.created,
            "zero_ticks": {str(k): int(v) for k, v in sorted(self.zero_ticks.items())},
        }
        with atomic_open(path) as f:
            json.dump(doc, f, indent=1)

    @classmethod
    def load(cls, path: str) -> JoyLoCalibration:
        try:
            with open(path) as f:
                doc = json.load(f)
        except FileNotFoundError:
            raise CalibrationError(
                f"no JoyLo calibration at {path!r}: hold JoyLo in the neutral pose and run "
                "python -m brs_jax.hw.teleop --calibrate-joylo"
            ) from None
        except json.JSONDecodeError as e:
            raise CalibrationError(f"{path}: invalid JSON: {e}") from e
        if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
            raise CalibrationError(f"{path}: not a JoyLo calibration (format must be {CALIBRATION_FORMAT!r})")
        zeros = doc.get("zero_ticks")
        if not isinstance(zeros, dict) or not all(
            isinstance(v, int) and 0 <= v < dxl.TICKS_PER_REV for v in zeros.values()
        ):
            raise CalibrationError(f"{path}: 'zero_ticks' must map motor ids to ints in [0, 4096)")
        return cls({int(k): v for k, v in zeros.items()}, str(doc.get("created", "")))


# --- the device -------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class JoyLoReading:
    """One read of both arms: R1-space joint angles (unclipped), velocities, and the clipped command."""

    q: Mapping[str, np.ndarray]
    qd: Mapping[str, np.ndarray]

    def command(self, side: str) -> np.ndarray:
        """Joint targets for the R1, clipped to its limits."""
        return np.clip(self.q[side], _ARM_LOW, _ARM_HIGH)

    def excursion(self, side: str) -> np.ndarray:
        """True where JoyLo is outside the R1's joint range (the command is clamped there)."""
        return (self.q[side] < _ARM_LOW) | (self.q[side] > _ARM_HIGH)


class JoyLoArms:
    """Both JoyLo arms on one bus: passive (torque off, read only) or bilateral (current mode)."""

    def __init__(
        self,
        bus: dxl.DynamixelBus,
        config: JoyLoConfig = JoyLoConfig(),
        calibration: JoyLoCalibration | None = None,
    ) -> None:
        self.bus = bus
        self.cfg = config
        self.calibration = calibration
        self.mode: Mode | None = None
        self.faulted = False
        self._ids = config.ids()
        self._masters = config.masters("left") + config.masters("right")
        self._master_idx = np.asarray([self._ids.index(i) for i in self._masters])
        self._signs = np.concatenate([config.signs(s) for s in SIDES])
        self._reset = np.concatenate([config.reset(s) for s in SIDES])
        self._centers = window_centers(self._signs, self._reset)
        self._rel: np.ndarray | None = None
        self._limit = np.full(len(self._ids), float(config.current_limit_ma or 0))
        # Each motor's index in ``_masters`` (a slave gets its master's current).
        owner = {}
        for side in SIDES:
            for m in ARM_MOTORS:
                for i in m:
                    owner[self.cfg.first_id(side) + i] = self._masters.index(self.cfg.first_id(side) + m[0])
        self._owner = np.asarray([owner[i] for i in self._ids])
        self._reverse = [i in set(config.slaves("left") + config.slaves("right")) for i in self._ids]

    # --- set-up --------------------------------------------------------------------------------------
    def connect(self, mode: Mode) -> None:
        """Check every motor answers, then configure: torque off, slaves reversed, operating mode
        (position for passive, current for bilateral), zero goal currents, torque on for bilateral."""
        if mode not in ("passive", "bilateral"):
            raise ValueError(f"JoyLo mode must be 'passive' or 'bilateral', got {mode!r}")
        self._guarded(lambda: self._configure(mode))
        self.mode = mode
        self.faulted = False
        self._rel = None

    def _configure(self, mode: Mode) -> None:
        missing = []
        for i in self._ids:
            try:
                model = self.bus.ping(i)
            except dxl.BusError:
                missing.append(i)
                continue
            if model != dxl.XL330_M288_MODEL:
                raise JoyLoFault(f"motor {i} is model {model}, expected XL330-M288 ({dxl.XL330_M288_MODEL})")
        if missing:
            raise JoyLoFault(
                f"JoyLo motors {missing} do not answer on {self.bus.port_name} (check power, wiring, "
                "ids and baud rate 3 Mbit/s in Dynamixel Wizard)"
            )
        self.bus.set_torque(self._ids, False)
        self.bus.set_drive_mode(self._ids, self._reverse)
        self.bus.set_operating_mode(self._ids, dxl.MODE_CURRENT if mode == "bilateral" else dxl.MODE_POSITION)
        if mode == "bilateral":
            limits = self.bus.sync_read(self._ids, (dxl.CURRENT_LIMIT,))[dxl.CURRENT_LIMIT.name]
            cap = self.cfg.current_limit_ma
            self._limit = limits.astype(np.float64) if cap is None else np.minimum(limits, cap).astype(float)
            self.bus.sync_write(dxl.GOAL_CURRENT, self._ids, [0] * len(self._ids))
            self.bus.set_torque(self._ids, True)

    def calibrate(self, samples: int = 10) -> JoyLoCalibration:
        """Record the neutral pose (hold JoyLo there): each master's median single-turn reading."""
        reads = np.stack([self._guarded(lambda: self.bus.read_state(self._ids))[0] for _ in range(samples)])
        zero = np.mod(np.median(reads, axis=0)[self._master_idx].round(), dxl.TICKS_PER_REV).astype(int)
        stamp = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        self.calibration = JoyLoCalibration({i: int(z) for i, z in zip(self._masters, zero)}, stamp)
        self._rel = None
        return self.calibration

    # --- the loop ------------------------------------------------------------------------------------
    def read(self) -> JoyLoReading:
        """One sync read of all 16 motors → R1-space angles and velocities of both arms."""
        if self.calibration is None:
            raise CalibrationError("JoyLo is not calibrated: load a calibration file or call calibrate()")
        self._check_usable()
        pos, vel = self._guarded(lambda: self.bus.read_state(self._ids))
        raw = pos[self._master_idx].astype(np.float64)
        zero = self.calibration.zeros(self._masters)
        if self._rel is None:
            self._rel = initial_relative_ticks(raw, zero, self._centers)
        else:
            self._rel = tracked_relative_ticks(self._rel, raw, zero)
        q = self._reset + self._signs * self._rel / TICKS_PER_RAD
        qd = self._signs * vel[self._master_idx] * VEL_UNIT_RAD_S
        return JoyLoReading({"left": q[:6], "right": q[6:]}, {"left": qd[:6], "right": qd[6:]})

    def apply_bilateral(
        self, reading: JoyLoReading, q_robot: Mapping[str, np.ndarray], qd_robot: Mapping[str, np.ndarray]
    ) -> np.ndarray:
        """Write the bilateral law's goal currents (pulling JoyLo toward the robot's measured arms);
        returns the current of every motor in ``ids`` order."""
        if self.mode != "bilateral":
            raise RuntimeError("apply_bilateral needs connect('bilateral')")
        self._check_usable()
        q_j = np.concatenate([reading.q[s] for s in SIDES])
        qd_j = np.concatenate([reading.qd[s] for s in SIDES])
        q_r = np.concatenate([np.asarray(q_robot[s], np.float64)[:6] for s in SIDES])
        qd_r = np.concatenate([np.asarray(qd_robot[s], np.float64)[:6] for s in SIDES])
        master_limit = self._limit[self._master_idx]
        cur = bilateral_currents(q_j, qd_j, q_r, qd_r, self._signs, self.cfg.kp, self.cfg.kd, master_limit)
        per_motor = np.clip(cur[self._owner], -self._limit, self._limit).astype(np.int64)
        self._guarded(lambda: self.bus.sync_write(dxl.GOAL_CURRENT, self._ids, per_motor))
        return per_motor

    def safe_stop(self) -> bool:
        """Zero goal currents on every motor (broadcast: reaches motors that cannot reply). True if sent."""
        if self.mode != "bilateral":
            return True
        try:
            self.bus.sync_write(dxl.GOAL_CURRENT, self._ids, [0] * len(self._ids))
            return True
        except dxl.BusError:
            return False

    def recover(self) -> None:
        """After a fault: re-check and re-configure every motor (rebooted ones come back with defaults) and
        re-derive the angles from one reading."""
        self.connect(self.mode or "passive")

    def close(self) -> None:
        """Zero currents, torque off (best effort), close the port."""
        try:
            if self.bus.is_open:
                self.safe_stop()
                self.bus.set_torque(self._ids, False)
        except dxl.BusError:
            pass
        finally:
            self.bus.close()

    def _check_usable(self) -> None:
        if self.faulted:
            raise JoyLoFault("JoyLo is in a fault state; call recover() first")

    def _guarded(self, op: Callable[[], T]) -> T:
        """Run a bus operation; on failure: fault state, zero currents, :class:`JoyLoFault`."""
        try:
            return op()
        except dxl.BusError as e:
            self.faulted = True
            sent = self.safe_stop()
            raise JoyLoFault(
                f"JoyLo bus fault: {e}; zero goal currents {'sent' if sent else 'could NOT be sent'}", e
            ) from e


class BilateralLoop(ThreadOwner):
    """JoyLo's bus on its own thread: each iteration is one sync read and, in bilateral mode, one sync write
    of the law's currents toward the newest robot arm state given to :meth:`set_robot` (nothing is written
    until the first one). The teleop loop reads :meth:`latest`. A bus fault ends the thread with zero
    currents already sent (:meth:`JoyLoArms._guarded`) and is raised by the next :meth:`latest`, so the
    caller stops the base within one of its own periods."""

    def __init__(self, arms: JoyLoArms, hz: float = 500.0) -> None:
        self.arms = arms
        self.hz = hz
        self._lock = threading.Lock()
        self._robot: tuple[dict[str, np.ndarray], dict[str, np.ndarray]] | None = None
        self._reading: JoyLoReading | None = None
        self._fresh = threading.Event()
        self._thread: PeriodicThread | None = None
        self.iterations = 0

    def start(self, timeout_s: float = 1.0) -> BilateralLoop:
        """Start the thread and wait for its first reading (a fault on it is raised here)."""
        self._fresh.clear()
        self._reading = None
        self._thread = PeriodicThread("joylo-bilateral", self.hz, self._step, lambda e: self._fresh.set())
        self._thread.start()
        if not self._fresh.wait(timeout_s):
            raise JoyLoFault(f"JoyLo gave no reading within {timeout_s} s")
        self.latest()
        return self

    def _step(self) -> None:
        reading = self.arms.read()
        with self._lock:
            self._reading, robot = reading, self._robot
        self._fresh.set()
        if robot is not None and self.arms.mode == "bilateral":
            self.arms.apply_bilateral(reading, *robot)
        self.iterations += 1

    def set_robot(self, q_robot: Mapping[str, np.ndarray], qd_robot: Mapping[str, np.ndarray]) -> None:
        """The robot's measured arms (rad, rad/s) the currents pull JoyLo toward from now on."""
        robot = ({s: np.asarray(q_robot[s], np.float64) for s in SIDES},
                 {s: np.asarray(qd_robot[s], np.float64) for s in SIDES})  # fmt: skip
        with self._lock:
            self._robot = robot

    def latest(self) -> JoyLoReading:
        """The newest reading; raises the thread's :class:`JoyLoFault` (or error) once it has stopped."""
        if self._thread is None:
            raise RuntimeError("BilateralLoop.start() was not called")
        if self._thread.error is not None:
            e = self._thread.error
            raise e if isinstance(e, JoyLoFault) else JoyLoFault(f"JoyLo loop failed: {e!r}") from e
        with self._lock:
            assert self._reading is not None  # start() waited for it
            return self._reading

    def stop(self) -> None:
        super().stop()
        with self._lock:
            self._robot = None
