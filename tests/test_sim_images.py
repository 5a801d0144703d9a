"""Camera images of the simulated cameras (``PointCloudConfig.rgb_cameras``): the point-cloud sensor's ray grids
read as pinhole images, ``rgb/<camera>`` (H, W, 3) uint8, on the lift_box task the image baselines run on."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from brs_jax import config, layout, sim
from brs_jax.sim import render
from brs_jax.sim.pointcloud import PointCloudConfig

TASK = "lift_box"
BOX_RGB = (217, 140, 51)  # the box geom's rgba 0.85 0.55 0.2 as the sensor's uint8 colour


def with_images(cfg, cameras=layout.CAMERAS):
    return dataclasses.replace(cfg, pointcloud=dataclasses.replace(cfg.pointcloud, rgb_cameras=cameras))


@pytest.fixture(scope="module")
def env_on(env):
    return sim.make(TASK, with_images(env.config))


@pytest.fixture(scope="module")
def states(env, env_on):
    """(off, on) reset states of one seed and the states one hold step later."""
    out = []
    for e in (env, env_on):
        s0 = jax.jit(e.reset)(jax.random.key(4))
        action = jnp.zeros(layout.ACTION_DIM).at[3:7].set(e.norm_stats.normalize_prop(s0.obs)[3:7])
        out.append((s0, jax.jit(e.step)(s0, action)))
    return out


def test_images_are_off_by_default_and_named_cameras_are_checked():
    for task in sim.TASKS:
        sensor = getattr(sim.default_config(task), "pointcloud", None)  # wipe_table has no cameras
        assert sensor is None or sensor.rgb_cameras == ()
    with pytest.raises(ValueError, match=r"rgb_cameras=\('head,left_wrist',\): expected distinct names"):
        config.apply_overrides(sim.default_config(TASK), ["pointcloud.rgb_cameras=head,left_wrist"])
    with pytest.raises(ValueError, match="expected distinct names"):
        PointCloudConfig(rgb_cameras=("head", "head"))


def test_images_have_the_ray_grids_shape_and_leave_every_other_observation_identical(env, env_on, states):
    pc = env_on.config.pointcloud
    sizes = {"head": pc.head_rays, "left_wrist": pc.wrist_rays, "right_wrist": pc.wrist_rays}
    for off, on in zip(*states):
        extra = set(on.obs) - set(off.obs)
        assert extra == {layout.rgb_key(c) for c in layout.CAMERAS} and set(off.obs) <= set(on.obs)
        for cam, (w, h) in sizes.items():
            img = on.obs[layout.rgb_key(cam)]
            assert img.shape == (h, w, 3) and img.dtype == jnp.uint8
        for k, v in off.obs.items():  # the cloud and proprioception: bit-identical with images on
            np.testing.assert_array_equal(np.asarray(v), np.asarray(on.obs[k]), err_msg=k)
        np.testing.assert_array_equal(off.data.qpos, on.data.qpos)
    head = np.asarray(states[1][0].obs[layout.rgb_key("head")])
    assert np.all(head == BOX_RGB, axis=-1).sum() > 10  # the head camera sees the box at the start
    assert len(np.unique(head.reshape(-1, 3), axis=0)) >= 4  # a picture: floor, box, clutter


def test_moving_the_box_changes_the_head_image_where_the_box_is(env_on, states):
    s = states[1][0]
    m = env_on.episode_model(s.info["task"])
    sense = jax.jit(lambda d: env_on.sensor(m, d, jax.random.key(0))[layout.rgb_key("head")])
    q = s.data.qpos
    moved = mjx.kinematics(m, s.data.replace(qpos=q.at[env_on.box_qadr + 1].add(0.25)))  # 25 cm to the left
    a, b = np.asarray(sense(s.data)), np.asarray(sense(moved))
    box_a, box_b = np.all(a == BOX_RGB, -1), np.all(b == BOX_RGB, -1)
    assert box_a.sum() > 10 and box_b.sum() > 10
    changed = np.any(a != b, -1)
    # Exactly the pixels the box left or reached change (the floor is flat: no shadow, no shading) ...
    assert changed[box_a ^ box_b].all() and not changed[~(box_a | box_b)].any()
    # ... and +y is left in the image: the box moved to smaller columns.
    cols = np.arange(a.shape[1])
    assert (cols * box_b).sum() / box_b.sum() < (cols * box_a).sum() / box_a.sum() - 2


def test_ray_cast_images_are_the_flat_renders_of_the_same_cameras(env_on, states):
    """The ray grid is a pinhole image: MuJoCo's unlit render of the same camera (``cameras.ZedCameras``,
    pixel centres on the rays) agrees within a colour level on ≥ 95 % of the pixels; the rest lie on edges."""
    from brs_jax.sim import cameras

    s = states[1][0]
    zed = cameras.ZedCameras(env_on, shading="flat")
    try:
        render.load_state(env_on, zed.model, zed.data, s)
        rendered = zed.render()
    finally:
        zed.close()
    for cam in layout.CAMERAS:
        ray = np.asarray(s.obs[layout.rgb_key(cam)]).astype(int)
        gl = rendered[cam][0].astype(int)
        assert ray.shape == gl.shape
        same = np.all(np.abs(ray - gl) <= 1, -1)  # the GL pipeline rounds colours by up to one level
        assert np.mean(same) >= 0.95, (cam, np.mean(same))  # the rest: edge pixels, rasterised vs ray
