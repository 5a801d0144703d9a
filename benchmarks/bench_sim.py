"""Speed of the batched MJX simulator against native MuJoCo, on the same MJCF, in one process.

Prints one JSON line:
  mjx_steps_per_s          {batch: physics steps/s} — one ``mjx.step`` of one environment is one step
  mjx_control_steps_per_s  {batch: 10 Hz env steps/s} — ``Env.step`` (controllers + 10 ticks of physics)
  native_steps_per_s       physics steps/s of ``mujoco.rollout`` (2 threads, batch 256)
  ratio_mjx_to_native      mjx_steps_per_s at the largest batch / native_steps_per_s
  pointcloud_ms_per_env    the point-cloud observation (ray casting + crop), per environment
  rgb_ms_per_env           what the camera images (``pointcloud.rgb_cameras``: all three cameras) add to it, per
                           environment: the sensor with images on minus off, timed interleaved (median of the
                           paired differences), at the point cloud's batch
  mjx_floor_steps_per_s    the largest batch again with contacts off / every constraint off: the bound
                           that contact and solver tuning cannot beat (``--skip-floors`` to leave out)
plus the task, the physics settings and the machine's load. Every number is a median over repeats after a
warm-up; compiles are excluded (and reported). The physics-only loops hold the controls of a reset state
(robot standing, box on the floor), so the contact set is the task's resting one.

    python benchmarks/bench_sim.py [--task put_box_on_shelf] [--batches 1,16,64,256] [--repeats 3]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import platform
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# isort: off
import brs_jax.sim  # noqa: F401  first: imports mujoco.mjx with its stdout notice sent to stderr

# isort: on
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx, rollout

from brs_jax import config, layout, mjx_env, sim
from brs_jax.compile_cache import enable_compilation_cache


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def bench_physics(env, batch: int, steps: int, repeats: int, disable: int = 0) -> tuple[float, float]:
    """Physics steps/s of ``batch`` environments stepping ``steps`` times in one jitted scan.

    ``disable`` (``mjtDisableBit`` flags) switches parts of the pipeline off — contacts, or every
    constraint — to measure the bound that tuning contacts and the solver cannot beat; that run uses the
    task's base model (no per-episode sizes) and data sized for the reduced model.
    """
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), batch))
    ctrl = jax.vmap(lambda s: _hold_ctrl(env, s))(states)
    tasks = states.info["task"]
    if disable:
        mj = copy.deepcopy(env.mj_model)
        mj.opt.disableflags |= disable
        reduced = mjx.put_model(mj)
        blank = mjx.make_data(reduced)  # constraint arrays sized for the reduced model
        data = jax.vmap(lambda q, v, c: blank.replace(qpos=q, qvel=v, ctrl=c))(
            states.data.qpos, states.data.qvel, ctrl
        )
    else:
        data = states.data.replace(ctrl=ctrl)

    def one(d, task):
        m = reduced if disable else env.episode_model(task)
        return jax.lax.scan(lambda x, _: (mjx.step(m, x), None), d, None, length=steps)[0]

    fn = jax.jit(jax.vmap(one))
    t = time.perf_counter()
    data = jax.block_until_ready(fn(data, tasks))
    compile_s = time.perf_counter() - t
    sec = _median_time(lambda: fn(data, tasks), repeats)
    return batch * steps / sec, compile_s


def _hold_ctrl(env, state) -> jax.Array:
    """Actuator controls that hold the reset configuration (base servo input kp * q)."""
    q = state.data.qpos
    base = env.base_kp * q[env.base_qadr]
    return jnp.concatenate([base, q[env.upper_qadr], q[env.finger_qadr]])


def bench_control(env, batch: int, steps: int, repeats: int) -> tuple[float, float]:
    """10 Hz ``Env.step`` calls per second (hold action), batched."""
    benv = mjx_env.VmapWrapper(env)
    states = jax.jit(benv.reset)(jax.random.split(jax.random.key(1), batch))
    hold = jax.vmap(lambda s: env.norm_stats.normalize_actions(_hold_parts(s)))(states)

    def run(s):
        return jax.lax.scan(lambda x, _: (benv.step(x, hold), None), s, None, length=steps)[0]

    fn = jax.jit(run)
    t = time.perf_counter()
    states = jax.block_until_ready(fn(states))
    compile_s = time.perf_counter() - t
    sec = _median_time(lambda: fn(states), repeats)
    return batch * steps / sec, compile_s


def _hold_parts(state) -> dict[str, jax.Array]:
    o = state.obs
    return {
        "mobile_base": jnp.zeros(3), "torso": o["qpos/torso"], "left_arm": o["qpos/left_arm"],
        "left_gripper": o["qpos/left_gripper"], "right_arm": o["qpos/right_arm"], "right_gripper": o["qpos/right_gripper"],
    }  # fmt: skip


def bench_native(env, batch: int, steps: int, repeats: int, threads: int) -> float:
    """Physics steps/s of ``mujoco.rollout`` on the same MJCF and the same initial states."""
    states = jax.device_get(jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), batch)))
    ctrl = np.asarray(jax.vmap(lambda s: _hold_ctrl(env, s))(states))
    m = env.mj_model
    d = mujoco.MjData(m)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    init = np.zeros((batch, mujoco.mj_stateSize(m, spec)))
    for i in range(batch):
        mjx.get_data_into(d, m, jax.tree.map(lambda x, i=i: x[i], states.data))
        mujoco.mj_getState(m, d, init[i], spec)
    controls = np.repeat(ctrl[:, None, :], steps, axis=1)
    datas = [mujoco.MjData(m) for _ in range(threads)]
    with rollout.Rollout(nthread=threads) as r:
        r.rollout(m, datas, init, controls)  # warm-up
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            r.rollout(m, datas, init, controls)
            times.append(time.perf_counter() - t)
    return batch * steps / float(np.median(times))


def _sensor_fn(env):
    return jax.jit(jax.vmap(lambda s, k: env.sensor(env.episode_model(s.info["task"]), s.data, k)))


def bench_pointcloud(env, batch: int, repeats: int) -> tuple[float, float]:
    """ms per environment of the sensor without images, and what images of every camera add to it (the
    same states and keys; on and off timed in turn, the median of the paired differences)."""
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(2), batch))
    pc = env.config.pointcloud
    on_cfg = dataclasses.replace(env.config, pointcloud=dataclasses.replace(pc, rgb_cameras=layout.CAMERAS))
    off, on = _sensor_fn(env), _sensor_fn(sim.make(env.name, on_cfg))
    keys = jax.random.split(jax.random.key(3), batch)
    jax.block_until_ready((off(states, keys), on(states, keys)))
    t_off, t_on = [], []
    for _ in range(5 * repeats):  # many short pairs: the difference is small beside the load's noise
        t_off.append(_median_time(lambda: off(states, keys), 1))
        t_on.append(_median_time(lambda: on(states, keys), 1))
    diff = np.median(np.asarray(t_on) - np.asarray(t_off))
    return 1000.0 * float(np.median(t_off)) / batch, 1000.0 * float(diff) / batch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--task", default="put_box_on_shelf", choices=sorted(sim.TASKS), help="task whose MJCF is timed"
    )
    p.add_argument("--batches", default="1,16,64,256", help="comma-separated batch sizes for MJX")
    p.add_argument("--physics-steps", type=int, default=100, help="physics steps per timed MJX call")
    p.add_argument("--control-steps", type=int, default=5, help="10 Hz env steps per timed call")
    p.add_argument("--native-batch", type=int, default=256, help="batch of the native rollout")
    p.add_argument("--native-steps", type=int, default=400, help="physics steps per native rollout")
    p.add_argument("--threads", type=int, default=2, help="threads of the native rollout")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats (median reported)")
    p.add_argument("--skip-control", action="store_true", help="do not time Env.step (saves its compiles)")
    p.add_argument(
        "--skip-floors",
        action="store_true",
        help="do not time the largest batch without contacts / without constraints (two extra compiles)",
    )
    p.add_argument("overrides", nargs="*", help="task config overrides, e.g. physics.timestep=0.01")
    args = p.parse_args()
    enable_compilation_cache()

    cfg = config.apply_overrides(sim.default_config(args.task), args.overrides)
    env = sim.make(args.task, cfg)
    batches = [int(b) for b in args.batches.split(",")]
    load_before = os.getloadavg()[0]
    physics, control, compile_s = {}, {}, {}
    for b in batches:
        physics[b], compile_s[f"physics_{b}"] = bench_physics(env, b, args.physics_steps, args.repeats)
        if not args.skip_control:
            control[b], compile_s[f"control_{b}"] = bench_control(env, b, args.control_steps, args.repeats)
    native = bench_native(env, args.native_batch, args.native_steps, args.repeats, args.threads)
    floors = {}
    if not args.skip_floors:
        dsbl = mujoco.mjtDisableBit
        for name, flag in (("no_contacts", dsbl.mjDSBL_CONTACT), ("no_constraints", dsbl.mjDSBL_CONSTRAINT)):
            floors[name], _ = bench_physics(env, max(batches), args.physics_steps, args.repeats, int(flag))
    pc_ms, rgb_ms = bench_pointcloud(env, 16, args.repeats) if hasattr(env, "sensor") else (None, None)
    out = {
        "bench": "sim",
        "task": args.task,
        "step_unit": "mjx_steps_per_s and native_steps_per_s count physics steps (one mjx.step / mj_step of one "
        "environment); mjx_control_steps_per_s counts 10 Hz Env.step calls (each = 10 controller ticks x "
        f"{env.physics.substeps} physics steps)",
        "mjx_steps_per_s": {str(b): round(v, 1) for b, v in physics.items()},
        "mjx_control_steps_per_s": {str(b): round(v, 2) for b, v in control.items()},
        "native_steps_per_s": round(native, 1),
        "ratio_mjx_to_native": round(physics[max(batches)] / native, 3),
        # Bounds at the largest batch: MJX with contacts off / with every constraint off (diagnostic).
        "mjx_floor_steps_per_s": {k: round(v, 1) for k, v in floors.items()},
        "ratio_floor_to_native": {k: round(v / native, 3) for k, v in floors.items()},
        "pointcloud_ms_per_env": None if pc_ms is None else round(pc_ms, 3),
        "pointcloud_rays": env.config.pointcloud.num_rays if pc_ms is not None else None,
        "rgb_ms_per_env": None if rgb_ms is None else round(rgb_ms, 3),
        "rgb_sizes": None
        if rgb_ms is None
        else {n: [c.width, c.height] for n, c in zip(layout.CAMERAS, env.config.pointcloud.cameras)},
        "compile_s": {k: round(v, 1) for k, v in compile_s.items()},
        "physics": config.to_dict(env.physics),
        "model": {
            "nq": env.mj_model.nq,
            "nv": env.mj_model.nv,
            "ngeom": env.mj_model.ngeom,
            "contact_slots": int(env._data0._impl.contact.geom1.shape[0]),
        },
        "native_threads": args.threads,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "jax_device": str(jax.devices()[0]),
        },
        "loadavg_1m": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)},
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
