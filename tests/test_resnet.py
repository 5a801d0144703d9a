"""The ResNet-18 encoder: torchvision's parameter count and layout, parity with a torch forward pass, the
torchvision state_dict converter and its errors, input handling, determinism."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brs_jax import networks
from brs_jax.convert import ConvertError
from brs_jax.models import resnet
from tests.fixtures.make_torch_resnet_reference import synthetic_state_dict
from tests.fixtures.small_image_models import TINY_RESNET, count_specs

FIXTURE = Path(__file__).parent / "fixtures" / "torch_resnet18_reference.npz"
R18 = resnet.ResNetConfig()
TRUNK = resnet.ResNetConfig(out_dim=None)


@pytest.fixture(scope="module")
def reference() -> dict:
    ref = np.load(FIXTURE)
    out = {k: ref[k] for k in ("images", "features", "output")}
    for layout_name in ("gn_shapes", "bn_shapes"):
        out[layout_name] = {k: tuple(v) for k, v in json.loads(str(ref[layout_name])).items()}
    return out


def _count(cfg: resnet.ResNetConfig) -> int:
    return count_specs(resnet.param_specs(cfg))


def test_parameter_counts_match_torchvision(reference):
    # torchvision resnet18 without fc: 11,176,512 (BatchNorm and GroupNorm both have weight + bias per channel)
    assert _count(TRUNK) == resnet.RESNET18_TRUNK_PARAMS == 11_176_512
    assert _count(R18) == 11_176_512 + 512 * 512 + 512  # + the paper's 512-d output layer
    # the layout is torchvision's: every key and shape of the stock model except BN buffers and the classifier
    stock = {
        k: s
        for k, s in reference["bn_shapes"].items()
        if not k.startswith("fc.")
        and k.rsplit(".", 1)[-1] not in ("running_mean", "running_var", "num_batches_tracked")
    }
    assert resnet.torchvision_shapes(TRUNK) == stock
    assert resnet.torchvision_shapes(R18) == reference["gn_shapes"]
    params = resnet.init(TINY_RESNET, jax.random.key(0))
    assert networks.count_params(params) == _count(TINY_RESNET) == 26_600  # the CPU-sized test encoder


def test_forward_matches_torchvision_groupnorm_resnet18(reference):
    params = resnet.from_torchvision(R18, synthetic_state_dict(reference["gn_shapes"]))
    fwd = jax.jit(lambda p, x: (resnet.feature_map(R18, p, x), resnet.apply(R18, p, x)))
    features, output = fwd(params, jnp.asarray(reference["images"]))
    assert features.shape == reference["features"].shape == (2, 2, 2, 512)  # 64×48 → ⌈/32⌉
    for got, want in ((features, reference["features"]), (output, reference["output"])):
        err = np.abs(np.asarray(got) - want) / np.maximum(1.0, np.abs(want))
        assert err.max() < 1e-4, err.max()


def test_batchnorm_state_dict_loads_with_replaced_classifier(reference):
    sd = synthetic_state_dict(reference["bn_shapes"])  # stock resnet18: BN buffers, 1000-way fc
    fresh = resnet.init(R18, jax.random.key(1))
    params = resnet.from_torchvision(R18, sd, classifier="replace", params=fresh)
    np.testing.assert_array_equal(params["fc"]["kernel"], fresh["fc"]["kernel"])
    w = sd["layer2.0.downsample.0.weight"]  # (out, in, 1, 1) → (1, 1, in, out)
    np.testing.assert_array_equal(
        params["layer2"]["0"]["downsample"]["0"]["kernel"], np.transpose(w, (2, 3, 1, 0))
    )
    np.testing.assert_array_equal(params["layer3"]["1"]["bn2"]["scale"], sd["layer3.1.bn2.weight"])
    assert jax.tree.structure(params) == jax.tree.structure(fresh)
    # the trunk alone (ACT's backbone) takes the same state_dict without its classifier
    trunk = resnet.from_torchvision(TRUNK, sd, classifier="replace")
    assert "fc" not in trunk
    with pytest.raises(
        ConvertError, match=r"'fc.weight': expected shape \(512, 512\), got \(1000, 512\)"
    ) as err:
        resnet.from_torchvision(R18, sd)
    assert "classifier='replace'" in str(err.value)
    with pytest.raises(ValueError, match="needs params"):
        resnet.from_torchvision(R18, sd, classifier="replace")


def test_converter_lists_every_bad_key(reference):
    sd = {"backbone." + k: v for k, v in synthetic_state_dict(reference["gn_shapes"]).items()}
    del sd["backbone.layer1.0.conv1.weight"]
    sd["backbone.layer4.1.bn2.bias"] = np.zeros(7, np.float32)
    sd["backbone.layer5.0.conv1.weight"] = np.zeros((1, 1, 1, 1), np.float32)
    sd["backbone.bn1.running_var"] = np.ones(3, np.float32)
    with pytest.raises(ConvertError) as err:
        resnet.from_torchvision(R18, sd, prefix="backbone.")
    msg = str(err.value)
    assert "4 problem(s)" in msg
    assert "missing key 'layer1.0.conv1.weight' (expected shape (64, 64, 3, 3))" in msg
    assert "key 'layer4.1.bn2.bias': expected shape (512,), got (7,)" in msg
    assert "unexpected key 'layer5.0.conv1.weight'" in msg
    assert "key 'bn1.running_var': expected shape (64,), got (3,)" in msg


def test_inputs_shapes_and_determinism():
    params = resnet.init(TINY_RESNET, jax.random.key(0))
    again = resnet.init(TINY_RESNET, jax.random.key(0))
    other = resnet.init(TINY_RESNET, jax.random.key(1))
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(again)))
    assert not np.array_equal(params["conv1"]["kernel"], other["conv1"]["kernel"])
    images = np.random.default_rng(0).integers(0, 256, (2, 3, 40, 72, 3), dtype=np.uint8)
    fwd = jax.jit(lambda p, x: resnet.apply(TINY_RESNET, p, x))
    out = fwd(params, images)
    assert out.shape == (2, 3, 32)  # leading axes kept
    np.testing.assert_allclose(fwd(params, images.astype(np.float32) / 255.0), out, rtol=1e-5, atol=1e-6)
    fmap = resnet.feature_map(TINY_RESNET, params, images[0])
    assert fmap.shape == (3, 2, 3, 32)  # 40 → 20 → 10 → 5 → 3 → 2; 72 → 36 → 18 → 9 → 5 → 3
    with pytest.raises(ValueError, match="images: expected uint8"):
        resnet.apply(TINY_RESNET, params, images.astype(np.int32))
    with pytest.raises(ValueError, match="group_size=16 must divide"):
        resnet.ResNetConfig(widths=(8, 16, 32, 64))
