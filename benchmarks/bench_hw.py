"""The hardware process: bus cycle time and the teleop loop's rate on the emulated JoyLo + the simulated R1.

Prints one JSON line:
  sync_cycle_ms   median of one bus cycle as the teleop loop does it: a sync read of Present Velocity +
                  Present Position of all 16 XL330 (one read of 8 bytes each) + a sync write of 16 goal
                  currents, on the protocol-2.0 emulator behind a pty at 3 Mbit/s (p90 and the read/write
                  parts alongside; replies later than the packet timeout are counted in bus_errors)
  loop_hz         iterations per second of the teleop control loop (target 100 Hz) over ``--seconds``: JoyLo
                  in bilateral mode on the emulated bus, Joy-Con reports at 66 Hz, the simulated R1
                  (wipe_table, native MuJoCo) ticking in real time in its own thread, recording at 10 Hz
  bilateral_hz    iterations per second of JoyLo's bilateral current loop (its own thread, target 500 Hz,
                  goal >= 400 Hz) beside that teleop loop, over the same window
  loop_work_ms    median time an iteration works (the rest of the 10 ms it sleeps), robot_tick_hz the R1
                  interface's own tick rate, overruns the iterations that missed their deadline by a period

  fusion_hz       point-cloud fusion cycles per second (goal >= 30, the reference's publish rate): three
                  640 x 360 ZED clouds as rosbridge delivers them (PointCloud2, base64) + joint positions in,
                  one 4096-point PointCloud2 out (``brs_jax.hw.pcd_fusion``, random downsampling, a new message
                  set each cycle); fusion_cycle_ms its p50/p90, fusion_decoded_points the points decoded per
                  cycle; for scale zed_full_decode_ms (decoding one whole cloud) and zed_json_parse_ms (parsing
                  one such message's JSON, which the rosbridge link pays per message received)
  rosbridge_cloud_kbps  kbit/s that a 30 Hz 4096-point fused cloud costs on the rosbridge JSON link (stand-in
                  server -> client on loopback, text frames' bytes), unthrottled and with the backend's 100 ms
                  throttle_rate (rosbridge_cloud_throttled_kbps), with the received rates

The emulator runs in its own process (``python -m tests.hw.servo_emulator``), like a real bus that does not
share this process's GIL. Self-contained; run under ``flock /tmp/brs_cpu.lock`` on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)  # the emulator and the HID fakes live under tests/hw

from brs_jax.hw import dynamixel as dxl  # noqa: E402
from brs_jax.hw.joycon import AxisCalibration, JoyConDevice, StickCalibration  # noqa: E402
from brs_jax.hw.joylo import BilateralLoop, JoyLoArms  # noqa: E402
from brs_jax.hw.recorder import Recorder  # noqa: E402
from brs_jax.hw.robot import R1Interface, SafetyConfig  # noqa: E402
from brs_jax.hw.teleop import JoyLoJoyCons, Teleop  # noqa: E402
from tests.hw.hid_reports import FakeJoyConHID, report_0x30  # noqa: E402


def start_emulator() -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.hw.servo_emulator"], cwd=ROOT, stdin=subprocess.PIPE,
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    return proc, proc.stdout.readline().strip()


def bench_sync_cycle(port: str, cycles: int, warmup: int, latency_ms: float) -> dict[str, float]:
    bus = dxl.DynamixelBus(port, latency_ms=latency_ms).open()
    ids = list(range(16))
    reads, writes, totals = [], [], []
    errors = 0
    try:
        for i in range(warmup + cycles):
            t0 = time.perf_counter()
            try:
                bus.read_state(ids)
            except dxl.BusError:  # a reply later than the timeout: counted, not timed
                errors += 1
                continue
            t1 = time.perf_counter()
            bus.sync_write(dxl.GOAL_CURRENT, ids, [0] * 16)
            t2 = time.perf_counter()
            if i >= warmup:
                reads.append(t1 - t0)
                writes.append(t2 - t1)
                totals.append(t2 - t0)
    finally:
        bus.close()
    ms = lambda xs: 1e3 * statistics.median(xs)  # noqa: E731
    return {
        "sync_cycle_ms": round(ms(totals), 3),
        "sync_cycle_p90_ms": round(1e3 * float(np.percentile(totals, 90)), 3),
        "sync_read_ms": round(ms(reads), 3),
        "sync_write_ms": round(ms(writes), 3),
        "sync_read_timeout_ms": round(bus.sync_read_timeout_ms(16, 8), 3),
        "bus_latency_ms": latency_ms,
        "bus_errors": errors,
    }


def bench_loop(port: str, seconds: float, warmup_s: float, latency_ms: float) -> dict[str, float]:
    from brs_jax.hw.sim_backend import SimR1Backend

    axis = AxisCalibration((1950, 2050), (600, 3500))
    sticks = StickCalibration({s: {"horizontal": axis, "vertical": axis} for s in ("left", "right")})
    bus = dxl.DynamixelBus(port, latency_ms=latency_ms).open()
    joylo = JoyLoArms(bus)
    joylo.connect("bilateral")
    joylo.calibrate()
    hids = {s: FakeJoyConHID() for s in ("left", "right")}
    bilateral = BilateralLoop(joylo, hz=500.0)  # JoyLo's read + current write on its own thread
    station = JoyLoJoyCons(joylo, {s: JoyConDevice(s, hids[s]).open() for s in hids}, sticks, loop=bilateral)
    stop = threading.Event()

    def joycons() -> None:  # the controllers' ~66 Hz report stream; A at the start: recording on
        k = 0
        while not stop.is_set():
            k += 1
            for s, h in hids.items():
                h.push(report_0x30(timer=k, buttons=["a"] if (s == "right" and k == 5) else []))
            time.sleep(0.015)

    robot = R1Interface(SimR1Backend("wipe_table"), SafetyConfig(home_speed=4.0, torso_speed=2.0)).start()
    feeder = threading.Thread(target=joycons, daemon=True)
    with tempfile.TemporaryDirectory() as tmp:
        recorder = Recorder(tmp)
        teleop = Teleop(robot, station, recorder)
        try:
            robot.wait_homed(60)
            teleop.begin()
            feeder.start()
            teleop.run(duration=warmup_s)
            n0, b0, t0 = teleop.iterations, bilateral.iterations, time.perf_counter()
            teleop.run(duration=seconds)
            elapsed = time.perf_counter() - t0
            hz = (teleop.iterations - n0) / elapsed
            result = {
                "loop_hz": round(hz, 2),
                "bilateral_hz": round((bilateral.iterations - b0) / elapsed, 1),
                "bilateral_target_hz": 500.0,
                "loop_target_hz": teleop.cfg.hz,
                "loop_work_ms": round(teleop.loop.work_ms(), 3),
                "loop_overruns": teleop.loop.overruns,
                "robot_tick_hz": round(robot.tick_hz, 2),
                "recorded_samples": recorder.length,
                "teleop_mode": teleop.mode,
                "joylo_faults": teleop.faults,
            }
        finally:
            stop.set()
            robot.close()
            station.close()
    return result


def bench_fusion(seconds: float, width: int = 640, height: int = 360) -> dict[str, float]:
    from brs_jax import layout
    from brs_jax.hw import pcd_fusion
    from brs_jax.hw import ros_msgs as msgs

    rng = np.random.default_rng(0)
    cfg = pcd_fusion.FusionConfig.from_task(layout.REFERENCE_TASKS["put_items_onto_shelves"])
    torso, left, right = [0.0] * 4, layout.NEUTRAL_LEFT_ARM, layout.NEUTRAL_RIGHT_ARM
    poses = pcd_fusion.camera_poses(torso, left, right)

    def message_set() -> dict[str, dict]:  # a room 0.3-3 m around each camera, 10 % invalid pixels
        out = {}
        for cam in msgs.ZED_CAMERAS:
            z = rng.uniform(0.3, 3.0, (height, width))
            u, v = np.meshgrid(np.linspace(1, -1, width), np.linspace(0.6, -0.6, height))
            xyz = np.stack([z, u * z, v * z], axis=-1).astype(np.float32)
            xyz[rng.random((height, width)) < 0.1] = np.nan
            rgb = rng.integers(0, 256, (height, width, 3)).astype(np.uint8)
            out[cam] = json.loads(
                json.dumps(msgs.pointcloud2(xyz, rgb, 1.0, frame_id=msgs.ZED_FRAME[cam], alpha=255))
            )
        return out

    sets = [message_set() for _ in range(3)]
    text = json.dumps({"op": "publish", "topic": msgs.ZED_POINTCLOUD["head"], "msg": sets[0]["head"]})
    t0 = time.perf_counter()
    json.loads(text)
    parse_ms = 1e3 * (time.perf_counter() - t0)
    t0 = time.perf_counter()
    msgs.PointCloud2View(sets[0]["head"]).points()
    full_ms = 1e3 * (time.perf_counter() - t0)
    cycles, decoded, inside = [], [], 0.0
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        t0 = time.perf_counter()
        views = {cam: msgs.PointCloud2View(m) for cam, m in sets[len(cycles) % len(sets)].items()}
        poses = pcd_fusion.camera_poses(torso, left, right)  # per cycle, as the node (new joint states)
        out = pcd_fusion.fuse(views, poses, cfg, rng, inside)
        msgs.pointcloud2(out.xyz, out.rgb, 1.0, seq=len(cycles))
        cycles.append(time.perf_counter() - t0)
        decoded.append(out.decoded)
        inside = out.inside_fraction
        assert len(out.xyz) == cfg.num_points
    warm = cycles[3:] or cycles
    return {
        "fusion_hz": round(len(warm) / sum(warm), 1),
        "fusion_cycle_ms": round(1e3 * statistics.median(warm), 2),
        "fusion_cycle_p90_ms": round(1e3 * float(np.percentile(warm, 90)), 2),
        "fusion_decoded_points": int(statistics.median(decoded)),
        "fusion_input_points": 3 * width * height,
        "zed_full_decode_ms": round(full_ms, 2),
        "zed_json_parse_ms": round(parse_ms, 2),
    }


def bench_rosbridge_cloud(seconds: float, hz: float = 30.0) -> dict[str, float]:
    from brs_jax.hw import ros_msgs as msgs
    from brs_jax.hw.rosbridge import RosbridgeClient, wait_until
    from tests.hw.rosbridge_standin import RosbridgeStandIn

    rng = np.random.default_rng(0)
    xyz = rng.uniform(-1, 2, (4096, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (4096, 3)).astype(np.uint8)
    out = {}
    for name, throttle_ms in (("", 0), ("_throttled", 100)):
        with RosbridgeStandIn() as standin:
            client = RosbridgeClient(standin.url)
            got = []
            client.subscribe(msgs.FUSED_POINTCLOUD, msgs.POINTCLOUD2, got.append, throttle_ms=throttle_ms)
            client.start()
            try:
                wait_until(lambda: msgs.FUSED_POINTCLOUD in standin.subs, 10.0)
                b0, t0, k = client.bytes_received, time.monotonic(), 0
                while time.monotonic() - t0 < seconds:
                    standin.publish(msgs.FUSED_POINTCLOUD, msgs.pointcloud2(xyz, rgb, time.time(), seq=k))
                    k += 1
                    time.sleep(max(0.0, t0 + k / hz - time.monotonic()))
                span = time.monotonic() - t0
                time.sleep(0.2)  # the last frames in flight (counted: they were published within the span)
                out[f"rosbridge_cloud{name}_kbps"] = round(8 * (client.bytes_received - b0) / span / 1e3, 1)
                out[f"rosbridge_cloud{name}_hz"] = round(len(got) / span, 1)
            finally:
                client.close()
    out["rosbridge_cloud_msg_bytes"] = len(json.dumps({"op": "publish", "topic": msgs.FUSED_POINTCLOUD,
                                                       "msg": msgs.pointcloud2(xyz, rgb, 0.0)}))  # fmt: skip
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cycles", type=int, default=1000, help="timed bus cycles (after --warmup)")
    p.add_argument("--warmup", type=int, default=100, help="untimed bus cycles first")
    p.add_argument("--seconds", type=float, default=5.0, help="timed seconds of the teleop loop")
    p.add_argument("--loop-warmup", type=float, default=1.0, help="untimed seconds of the loop first")
    p.add_argument(
        "--latency-ms",
        type=float,
        default=10.0,
        help="latency timer assumed for packet timeouts (the real U2D2: 1 ms; the Python emulator "
        "may answer later than that on a loaded machine)",
    )
    p.add_argument("--fusion-seconds", type=float, default=5.0, help="timed seconds of the fusion cycles")
    p.add_argument(
        "--rosbridge-seconds", type=float, default=3.0, help="seconds of 30 Hz clouds per throttle"
    )
    p.add_argument("--parts", nargs="+", choices=("bus", "fusion", "rosbridge"), default=["bus", "fusion", "rosbridge"],
                   help="what to measure: the JoyLo bus + teleop loop, the point-cloud fusion, the cloud's link cost")  # fmt: skip
    args = p.parse_args()
    out = {}
    if "bus" in args.parts:
        proc, port = start_emulator()
        try:
            out.update(bench_sync_cycle(port, args.cycles, args.warmup, args.latency_ms))
            out.update(bench_loop(port, args.seconds, args.loop_warmup, args.latency_ms))
        finally:
            proc.stdin.close()
            proc.wait(10)
    if "fusion" in args.parts:
        out.update(bench_fusion(args.fusion_seconds))
    if "rosbridge" in args.parts:
        out.update(bench_rosbridge_cloud(args.rosbridge_seconds))
    out.update({"machine": platform.machine(), "cpus": os.cpu_count(), "load_avg_1m": os.getloadavg()[0]})
    print(json.dumps(out))


if __name__ == "__main__":
    main()
