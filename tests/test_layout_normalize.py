"""The shared vocabulary and the one normalisation implementation."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brs_jax import layout
from brs_jax.normalize import FieldNorm, NormStats, NormStatsError

TASK = layout.REFERENCE_TASKS["put_items_onto_shelves"]


def test_layout_widths_and_slices():
    assert layout.ACTION_DIM == 21 and layout.PROP_DIM == 21
    assert layout.DECODE_PART_DIMS == {"mobile_base": 3, "torso": 4, "arms": 14}
    assert layout.ACTION_SLICES["left_gripper"] == slice(13, 14)
    assert layout.ACTION_SLICES["right_gripper"] == slice(20, 21)
    assert layout.DECODE_PART_SLICES["arms"] == slice(7, 21)
    assert layout.PROP_SLICES["qpos/left_arm"] == slice(7, 13)


def _raw_actions(rng, t):
    return {
        "mobile_base": rng.uniform(-0.5, 0.5, (t, 3)),
        "torso": rng.uniform(layout.TORSO_LOW, layout.TORSO_HIGH, (t, 4)),
        "left_arm": rng.uniform(layout.ARM_LOW, layout.ARM_HIGH, (t, 6)),
        "left_gripper": rng.uniform(0, 100, (t,)),
        "right_arm": rng.uniform(layout.ARM_LOW, layout.ARM_HIGH, (t, 6)),
        "right_gripper": rng.uniform(0, 100, (t,)),
    }


def test_reference_action_normalisation_matches_spec(rng):
    stats = NormStats.reference(TASK)
    raw = _raw_actions(rng, 7)
    a = stats.normalize_actions(raw)
    assert a.shape == (7, 21) and a.dtype == np.float32
    lo, hi = np.array([-0.3, -0.3, -0.4]), np.array([0.3, 0.3, 0.4])
    np.testing.assert_allclose(
        a[:, :3], np.clip(2 * (raw["mobile_base"] - lo) / (hi - lo) - 1, -1, 1), rtol=1e-5
    )
    tl, th = np.array(layout.TORSO_LOW), np.array(layout.TORSO_HIGH)
    np.testing.assert_allclose(a[:, 3:7], 2 * (raw["torso"] - tl) / (th - tl) - 1, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(a[:, 13], np.where(raw["left_gripper"] <= 50, 1.0, -1.0))
    back = stats.unnormalize_actions(a)
    np.testing.assert_allclose(back["torso"], raw["torso"], atol=1e-5)
    np.testing.assert_allclose(back["left_arm"], raw["left_arm"], atol=1e-5)
    np.testing.assert_array_equal(back["left_gripper"][:, 0], (raw["left_gripper"] <= 50).astype(np.float32))


def test_numpy_and_jax_paths_agree(rng):
    stats = NormStats.reference(TASK)
    raw = _raw_actions(rng, 5)
    a_np = stats.normalize_actions(raw)
    a_jx = jax.jit(stats.normalize_actions)({k: jnp.asarray(v) for k, v in raw.items()})
    np.testing.assert_allclose(np.asarray(a_jx), a_np, rtol=1e-6, atol=1e-6)


def test_prop_uses_first_six_arm_columns_and_gripper_strokes(rng):
    stats = NormStats.reference(TASK)
    raw = {
        "odom/base_velocity": np.zeros((3, 3)),
        "qpos/torso": np.zeros((3, 4)),
        "qpos/left_arm": np.zeros((3, 8)),  # HDAS messages may carry more than 6 joints
        "qpos/left_gripper": np.array([0.0, 50.0, 51.0]),
        "qpos/right_arm": np.zeros((3, 6)),
        "qpos/right_gripper": np.array([100.0, 10.0, 60.0]),
    }
    p = stats.normalize_prop(raw)
    assert p.shape == (3, 21)
    np.testing.assert_array_equal(p[:, 13], [1, 1, -1])
    np.testing.assert_array_equal(p[:, 20], [-1, 1, -1])


def test_bad_shapes_name_the_key():
    stats = NormStats.reference(TASK)
    raw = {k: np.zeros((2, d)) for k, d in layout.PROP_DIMS.items()}
    raw["qpos/torso"] = np.zeros((2, 3))
    with pytest.raises(NormStatsError, match="qpos/torso"):
        stats.normalize_prop(raw)
    del raw["qpos/torso"]
    with pytest.raises(NormStatsError, match="missing keys"):
        stats.normalize_prop(raw)


def test_json_round_trip_and_validation(tmp_path):
    task = dataclasses.replace(TASK, goal_low=(0.0, -1.0, 0.0), goal_high=(1.0, 1.0, 1.0))
    stats = NormStats.reference(task, source="unit")
    np.testing.assert_allclose(stats.normalize_goal(np.array([0.5, 0.0, 1.0])), [0.0, 0.0, 1.0])
    path = tmp_path / "norm.json"
    stats.save(str(path))
    back = NormStats.load(str(path))
    assert back.differences(stats) == []
    other = NormStats.reference(TASK, deploy=True)
    diff = stats.differences(other)
    assert any(d.startswith("action/mobile_base") for d in diff)
    with pytest.raises(NormStatsError, match="differ"):
        stats.check_compatible(other)
    d = stats.to_dict()
    d["action"]["torso"]["width"] = 5
    with pytest.raises(NormStatsError, match="torso"):
        NormStats.from_dict(d, "x.json")
    d = stats.to_dict()
    d["version"] = 99
    with pytest.raises(NormStatsError, match="version"):
        NormStats.from_dict(d, "x.json")


def test_fieldnorm_rejects_degenerate_ranges():
    with pytest.raises(NormStatsError):
        FieldNorm("minmax", 2, (0.0, 1.0), (1.0, 1.0))


def test_finite_input_never_normalises_to_inf_or_nan_and_real_values_are_bit_identical(rng):
    """A 2e38 joint value (finite float32) once overflowed ``2 (x - low)`` to inf; the clamp far outside the
    range must leave every real value bit for bit as the plain formula gives it, numpy and jitted alike."""
    stats = NormStats.reference(TASK)
    huge = np.float32(2e38)
    raw = {k: np.asarray(v, np.float32) for k, v in _raw_actions(rng, 64).items()}
    raw["torso"][0] = [huge, -huge, np.finfo(np.float32).max, 1e9]
    raw["left_arm"][1] = -np.finfo(np.float32).max
    for a in (stats.normalize_actions(raw), np.asarray(jax.jit(stats.normalize_actions)(raw))):
        assert np.isfinite(a).all(), a[:2]
        assert (np.sign(a[0, 3:7]) == [1, -1, 1, 1]).all()
        assert (np.abs(a[0, 3:7]) > 1e3).all()  # still far out, not wrapped or zeroed
    real = _raw_actions(np.random.default_rng(1), 256)
    real["torso"] = real["torso"] * 1.5  # out of range by half a range: unclipped, as the reference
    for k in ("torso", "left_arm"):
        f = stats.action[k]
        x = np.asarray(real[k], np.float32)
        lo, hi = np.asarray(f.low, np.float32), np.asarray(f.high, np.float32)
        plain = 2.0 * (x - lo) / (hi - lo) - 1.0
        assert f.normalize(x).tobytes() == plain.tobytes()
        jitted = jax.jit(f.normalize)(x)
        plain_jit = jax.jit(lambda v, lo=lo, hi=hi: 2.0 * (v - lo) / (hi - lo) - 1.0)(x)
        assert np.asarray(jitted).tobytes() == np.asarray(plain_jit).tobytes()


def test_grippers_binarise_as_the_reference_dataset_on_float64_strokes():
    """brs-algo ``dataset.py``: ``action/*_gripper <= 50`` on the stored float64, gripper states
    ``.astype(float32) <= 50``. A stroke just above 50 mm that rounds to 50.0 in float32 is an open action
    and a closed state."""
    stats = NormStats.reference(TASK)
    strokes = np.array([50.0 + 1e-6, np.nextafter(50.0, 51.0), 50.0, 50.0 - 1e-6, 50.0 + 4e-6, 49.0, 51.0])
    assert np.float32(strokes[0]) == 50.0  # the case: float32 rounding puts it on the threshold
    t = len(strokes)
    raw = {k: np.zeros((t, d)) for k, d in layout.ACTION_DIMS.items()}
    raw["left_gripper"], raw["right_gripper"] = strokes, strokes[::-1].copy()
    a = stats.normalize_actions(raw)
    np.testing.assert_array_equal(a[:, 13], np.where(strokes <= 50, 1.0, -1.0))  # the reference, float64
    np.testing.assert_array_equal(a[:, 20], np.where(strokes[::-1] <= 50, 1.0, -1.0))
    assert a[0, 13] == -1.0 and a[1, 13] == -1.0  # open, as the reference trains it
    prop = {k: np.zeros((t, d)) for k, d in layout.PROP_DIMS.items()}
    prop["qpos/left_gripper"] = strokes
    p = stats.normalize_prop(prop)
    np.testing.assert_array_equal(p[:, 13], (strokes.astype(np.float32) <= 50) * 2.0 - 1)  # the reference
    assert p[0, 13] == 1.0  # closed: the states are cast first
    # float32 (or jitted) input: the float32 comparison, as before.
    a32 = jax.jit(stats.normalize_actions)({k: v.astype(np.float32) for k, v in raw.items()})
    np.testing.assert_array_equal(
        np.asarray(a32)[:, 13], np.where(strokes.astype(np.float32) <= 50, 1.0, -1.0)
    )
