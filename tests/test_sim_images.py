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


@pytest.fixture(scope="module")
def collected(env_on, tmp_path_factory):
    """A tiny collection with images: two expert episodes cut at 6 steps, and their rollouts."""
    from brs_jax.sim import collect

    ro, _ = collect.ExpertRunner.build(env_on).run(np.arange(2), max_steps=6)
    episodes, attrs, _ = collect.select_episodes(ro, keep_failures=True)
    path = tmp_path_factory.mktemp("images") / "images.h5"
    collect.write_demos(env_on, path, episodes, attrs, 0.0)
    return path, ro


def test_a_tiny_collection_stores_the_images_and_the_loader_and_policy_preprocess_them_alike(
    env_on, collected, tmp_path
):
    import h5py

    from brs_jax.data import DataConfig, TrainLoader, keys
    from brs_jax.networks import ModelConfig
    from brs_jax.normalize import normalize_image
    from brs_jax.policy import PolicyCore

    path, ro = collected
    with h5py.File(path, "r") as f:
        for b in range(2):
            for cam in layout.CAMERAS:
                img = f[f"demo_{b}"][keys.rgb_image(cam)]
                assert img.dtype == np.uint8 and img.shape == (6, *ro.obs[layout.rgb_key(cam)].shape[2:])
                np.testing.assert_array_equal(img[()], ro.obs[layout.rgb_key(cam)][:, b])

    cfg = DataConfig(paths=(str(path),), cameras=("head", "left_wrist"), val_fraction=0.0, num_points=512,
                     cache_dir=str(tmp_path / "cache"), progress=False)  # fmt: skip
    with TrainLoader(cfg, batch_size=4) as loader:
        obs = loader.batch(0)["obs"]
    assert set(obs) == {"prop", "xyz", "rgb", "image/head", "image/left_wrist"}
    head = obs["image/head"]
    assert head.shape == (4, 2, 40, 64, 3) and head.dtype == np.float32
    assert obs["image/left_wrist"].shape == (4, 2, 16, 24, 3)
    assert head.min() >= 0.0 and head.max() <= 1.0 and len(np.unique(head)) > 3

    # Each batch image is one recorded frame, preprocessed bit for bit as the policy preprocesses that frame.
    raw = ro.obs[layout.rgb_key("head")].reshape(-1, 40, 64, 3)  # (T * B) frames
    core = PolicyCore(ModelConfig(num_points=512), env_on.norm_stats, cameras=("head",))
    policy_in = jax.jit(core.normalize)
    for img in head.reshape(-1, 40, 64, 3):
        frame = raw[np.flatnonzero([np.array_equal(np.round(img * 255), r) for r in raw])[0]]
        np.testing.assert_array_equal(img, normalize_image(frame))
        one = {k: v[:1, 0] for k, v in ro.obs.items()} | {layout.rgb_key("head"): frame[None]}
        np.testing.assert_array_equal(img, np.asarray(policy_in(one, jax.random.split(jax.random.key(0), 1))
                                                      [layout.image_key("head")][0]))  # fmt: skip
    levels = np.arange(256, dtype=np.uint8)
    np.testing.assert_array_equal(normalize_image(levels), np.asarray(jax.jit(normalize_image)(levels)))


def test_rgb_dp_trains_on_the_tiny_collection_and_lowers_its_loss(collected, tmp_path):
    """train.py runs RGB-DP through its policy head (models/heads.py): 30 steps on the 12 frames of two
    episodes lower the loss of a fixed batch, noise and timesteps below the trainer's initial params' (by 11 %)."""
    from brs_jax.data import DataConfig, TrainLoader
    from brs_jax.experiment import ExperimentConfig, TrainConfig
    from brs_jax.models import rgb_dp
    from brs_jax.models.resnet import ResNetConfig
    from brs_jax.train import build_programs, make_mesh, train

    path, _ = collected
    model = rgb_dp.RGBDPConfig(
        cameras=("head",), image_size=(40, 64), resnet=ResNetConfig(widths=(16, 32), blocks=(1, 1), group_size=8,
        out_dim=64), prop_hidden_dim=64, prop_out_dim=64, fusion_hidden_dims=(128,), cond_dim=64,
        unet_down_dims=(32, 64), diffusion_step_embed_dim=32,
    )  # fmt: skip
    data = DataConfig(paths=(str(path),), cameras=("head",), num_points=512, val_fraction=0.0,
                      cache_dir=str(tmp_path / "cache"), progress=False)  # fmt: skip
    tc = TrainConfig(num_steps=30, batch_size=8, lr=1e-3, lr_min=1e-3, warmup_steps=1, cosine_steps=1000,
                     log_every=10, val_every=0, checkpoint_every=30, async_checkpoint=False)  # fmt: skip
    cfg = ExperimentConfig(model=model, data=data, train=tc)
    assert (
        config.from_dict(ExperimentConfig, config.to_dict(cfg)) == cfg
    )  # the stored config keeps its family
    with TrainLoader(data, batch_size=8) as loader:
        batch = loader.batch(0)
    k_eps, k_t = jax.random.split(jax.random.key(7))
    eps = jax.random.normal(k_eps, (8, model.action_horizon, layout.ACTION_DIM))
    t = jax.random.randint(k_t, (8,), 0, model.num_train_timesteps)
    fixed_loss = jax.jit(lambda p: rgb_dp.loss_with_noise(model, p, batch, eps, t)[0])

    result = train(cfg, tmp_path / "run")
    assert result.step == 30
    initial = build_programs(cfg, make_mesh()).init(jax.random.key_data(jax.random.key(tc.seed))).params
    before, after = float(fixed_loss(initial)), float(fixed_loss(result.state.params))
    assert after < 0.92 * before, (before, after)
    with pytest.raises(config.ConfigError, match=r"data\.cameras=\(\): the rgb_dp model reads"):
        train(dataclasses.replace(cfg, data=dataclasses.replace(data, cameras=())), tmp_path / "other")
