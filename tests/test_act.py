"""ACT: parameter counts (paper-sized and CPU-sized), shapes, parity with ACT's own DETRVAE, the L1 and KL
terms against numpy on a fixed batch, padding, dropout and determinism, temporal ensembling against ACT's
own loop, a falling loss."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brs_jax import layout
from brs_jax.models import act, resnet
from tests.fixtures.small_image_models import (
    SMALL_ACT,
    act_act,
    act_loss,
    act_loss_with_noise,
    act_predict,
    count_specs,
    train_steps,
)

CFG = SMALL_ACT
FIXTURE = Path(__file__).parent / "fixtures" / "torch_act_reference.npz"


@pytest.fixture(scope="module")
def params():
    return act.init(CFG, jax.random.key(0))


@pytest.fixture(scope="module")
def batch():
    return act.fake_batch(CFG, 3, jax.random.key(1))


def test_parameter_counts():
    specs = act.param_specs(act.ACTConfig())
    assert count_specs(specs) == 83_946_517  # Zhao et al. report ~80 M
    assert count_specs(specs["backbone"]) == resnet.RESNET18_TRUNK_PARAMS  # one ResNet-18 for all cameras
    e, f = 512, 3200
    enc_layer = (e * 3 * e + 3 * e) + (e * e + e) + (e * f + f) + (f * e + e) + 2 * 2 * e
    dec_layer = 2 * ((e * 3 * e + 3 * e) + (e * e + e)) + (e * f + f) + (f * e + e) + 3 * 2 * e
    assert count_specs(specs["encoder"]) == count_specs(specs["cvae"]["encoder"]) == 4 * enc_layer
    assert count_specs(specs["decoder"]) == 7 * dec_layer + 2 * e
    assert count_specs(specs["query_embed"]) == 100 * e  # chunk size 100
    assert count_specs(act.param_specs(CFG)) == 90_477  # the CPU-sized test model


def test_shapes(params, batch):
    assert batch["actions"].shape == (3, 1, 8, 21) and batch["obs"]["image/head"].shape == (3, 1, 32, 64, 3)
    step = {k: v[:, -1] for k, v in batch["obs"].items()}
    noise = jnp.zeros((3, CFG.latent_dim))
    a_hat, mu, logvar = act_predict(
        CFG, params, step, batch["actions"][:, -1], batch["pad_mask"][:, -1], latent_noise=noise
    )
    assert a_hat.shape == (3, 8, layout.ACTION_DIM) and mu.shape == logvar.shape == (3, CFG.latent_dim)
    chunk = act_act(CFG, params, batch["obs"], jax.random.key(0))
    assert chunk.shape == (3, 8, layout.ACTION_DIM)
    # inference: zero latent, no dropout, the key is irrelevant; the image tokens are 1 × (2 cameras · 2) wide
    np.testing.assert_array_equal(act_act(CFG, params, batch["obs"], jax.random.key(1)), chunk)
    features = jax.jit(act.image_features, static_argnums=0)(CFG, params, step)
    assert features.shape == (3, 2, 1, 2, 32)  # (B, camera, h, w, C): 32×64 → 1×2
    tokens, pos = act._image_tokens(CFG, params, features)
    assert tokens.shape == (3, 4, CFG.hidden_dim) and pos.shape == (4, CFG.hidden_dim)
    # ACT concatenates each camera's own embedding along the width: both cameras get the same positions
    np.testing.assert_array_equal(pos[:2], pos[2:])
    with pytest.raises(ValueError, match="chunk_size=8"):
        act.loss(CFG, params, {**batch, "actions": batch["actions"][:, :, :5]}, jax.random.key(0))


_ACT_RENAMES = {  # ACT module → brs-jax params path (the rest of the key keeps its names)
    "input_proj_robot_state": "prop_proj",
    "cls_embed": "cvae.cls_embed",
    "encoder_action_proj": "cvae.action_proj",
    "encoder_joint_proj": "cvae.prop_proj",
    "latent_proj": "cvae.latent_proj",
}


def _params_from_act(sd: dict, template: dict) -> dict:
    """ACT's state_dict → brs-jax params (a test-only mapping; the backbone stays the template's)."""
    params = jax.tree.map(np.asarray, template)
    done = set()
    for key, value in sd.items():
        if key == "pos_table" or key.startswith("is_pad_head."):
            continue
        path = re.sub(r"^transformer\.(encoder|decoder)\.layers\.(\d+)\.", r"\1.layer_\2.", key)
        path = re.sub(r"^transformer\.decoder\.norm\.", "decoder.norm.", path)
        path = re.sub(r"^encoder\.layers\.(\d+)\.", r"cvae.encoder.layer_\1.", path)
        path = path.replace("multihead_attn", "cross_attn").replace(".in_proj_", ".in_proj.")
        head, _, rest = path.partition(".")
        *names, leaf = f"{_ACT_RENAMES.get(head, head)}.{rest}".split(".")
        node = params
        for n in names[:-1]:
            node = node[n]
        if isinstance(node[names[-1]], np.ndarray):  # nn.Embedding: the weight is the table
            node, leaf = node, names[-1]
            want = value
        else:
            node = node[names[-1]]
            leaf = {"weight": "scale" if "scale" in node else "kernel", "bias": "bias"}[leaf]
            want = value[:, :, 0, 0].T if value.ndim == 4 else (value.T if value.ndim == 2 else value)
        assert node[leaf].shape == want.shape, (key, node[leaf].shape, want.shape)
        node[leaf] = want
        done.add((*names, leaf))
    n_leaves = len(jax.tree.leaves(template)) - len(jax.tree.leaves(template["backbone"]))
    assert len(done) == n_leaves, (len(done), n_leaves)  # every non-backbone parameter came from ACT
    return params


def test_matches_acts_own_detrvae():
    ref = np.load(FIXTURE)
    cfg = dataclasses.replace(
        CFG,
        cameras=("cam0", "cam1"),
        chunk_size=6,
        dim_feedforward=48,
        dec_layers=1,  # ACT reads its first decoder layer's output, brs-jax the last: equal for one layer
        latent_dim=32,  # hard-coded in ACT
        resnet=resnet.ResNetConfig(widths=(8, 16, 16, 16), blocks=(1, 1, 1, 1), group_size=8, out_dim=None),
    )
    sd = {k[3:]: ref[k] for k in ref.files if k.startswith("sd/")}
    params = _params_from_act(sd, act.init(cfg, jax.random.key(0)))
    np.testing.assert_allclose(act.sinusoid_table(2 + 6, 32), sd["pos_table"][0], atol=1e-6)
    obs, features = {"prop": ref["qpos"]}, ref["features"]
    a_inf = act_predict(cfg, params, obs, features=features)[0]
    valid = ~ref["is_pad"]
    a_train, mu, logvar = act_predict(
        cfg, params, obs, ref["actions"], valid, latent_noise=ref["eps"], features=features
    )
    for got, want in ((a_inf, "a_inference"), (mu, "mu"), (logvar, "logvar"), (a_train, "a_train")):
        err = np.abs(np.asarray(got) - ref[want]) / np.maximum(1.0, np.abs(ref[want]))
        assert err.max() < 1e-5, (want, err.max())


def test_l1_and_kl_against_numpy(params, batch):
    rng = np.random.default_rng(0)
    noise = jnp.asarray(rng.normal(size=(3, CFG.latent_dim)), jnp.float32)
    value, metrics = act_loss_with_noise(CFG, params, batch, noise)
    step = {k: v[:, -1] for k, v in batch["obs"].items()}
    actions, valid = batch["actions"][:, -1], batch["pad_mask"][:, -1]
    a_hat, mu, logvar = (
        np.asarray(x, np.float64) for x in act_predict(CFG, params, step, actions, valid, latent_noise=noise)
    )
    assert not valid.all()  # the fixed batch has a padded chunk tail
    l1 = np.mean(
        np.abs(np.asarray(actions) - a_hat) * np.asarray(valid)[..., None]
    )  # ACT: mean over all entries
    kl = np.mean(np.sum(-0.5 * (1 + logvar - mu**2 - np.exp(logvar)), axis=1))
    np.testing.assert_allclose(metrics["l1"], l1, rtol=1e-5)
    np.testing.assert_allclose(metrics["kl"], kl, rtol=1e-5)
    np.testing.assert_allclose(value, l1 + 10.0 * kl, rtol=1e-5)
    assert metrics["kl"] > 0
    # the closed form on known values: KL(N(μ, σ²) ‖ N(0, 1)) per dim = (μ² + σ² − 1 − log σ²) / 2
    m, lv = np.array([[0.0, 1.0], [-2.0, 0.5]]), np.array([[0.0, 0.0], [np.log(4.0), -1.0]])
    want = np.mean([0.5, 0.5 * (4 + 4 - 1 - np.log(4.0)) + 0.5 * (0.25 + np.exp(-1.0) - 1 + 1.0)])
    np.testing.assert_allclose(act.kl_divergence(jnp.asarray(m), jnp.asarray(lv)), want, rtol=1e-6)


def test_padding_dropout_and_determinism(params, batch):
    noise = jnp.asarray(np.random.default_rng(1).normal(size=(3, CFG.latent_dim)), jnp.float32)
    value = act_loss_with_noise(CFG, params, batch, noise)[0]
    # padded actions are masked in the CVAE's keys and in the L1: changing them changes nothing
    pad = ~batch["pad_mask"][:, -1]
    moved = batch["actions"].at[:, -1].set(jnp.where(pad[..., None], -0.7, batch["actions"][:, -1]))
    np.testing.assert_allclose(
        act_loss_with_noise(CFG, params, {**batch, "actions": moved}, noise)[0], value, rtol=1e-6
    )
    real = batch["actions"].at[:, -1, 0].add(0.5)
    assert act_loss_with_noise(CFG, params, {**batch, "actions": real}, noise)[0] != value
    # dropout only in training; a fixed key gives a fixed loss
    train = [act_loss(CFG, params, batch, jax.random.key(k))[0] for k in (2, 2, 3)]
    assert train[0] == train[1] != train[2]
    evals = [act_loss(CFG, params, batch, jax.random.key(2), train=False)[0] for _ in range(2)]
    assert evals[0] == evals[1] != train[0]
    again = act.init(CFG, jax.random.key(0))
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(again)))


def _act_temporal_agg(chunks: np.ndarray, k: float) -> np.ndarray:
    """ACT's imitate_episodes.py loop (all_time_actions, exp(−k·i) over the populated rows), in numpy."""
    steps, size, dim = chunks.shape
    all_time = np.zeros((steps, steps + size, dim))
    out = []
    for t in range(steps):
        all_time[t, t : t + size] = chunks[t]
        current = all_time[:, t]
        current = current[np.all(current != 0, axis=1)]
        w = np.exp(-k * np.arange(len(current)))
        out.append((current * (w / w.sum())[:, None]).sum(axis=0))
    return np.array(out)


def test_temporal_ensembling_matches_act():
    cfg = dataclasses.replace(CFG, chunk_size=5, ensemble_k=0.3)  # a large k makes the weights matter
    rng = np.random.default_rng(2)
    chunks = rng.uniform(0.1, 1.0, (2, 12, 5, layout.ACTION_DIM))  # no zeros: ACT's "populated" test
    step = jax.jit(act.ensemble_step, static_argnums=0)
    buffer = act.ensemble_init(cfg, 2)
    got = []
    for t in range(12):
        a, buffer = step(cfg, buffer, chunks[:, t])
        got.append(a)
        if t == 6:  # env 1 starts a new episode after step 6
            buffer = act.ensemble_reset(buffer, jnp.array([False, True]))
    got = np.stack(got, axis=1)
    np.testing.assert_allclose(got[0], _act_temporal_agg(chunks[0], 0.3), rtol=1e-5)
    np.testing.assert_allclose(got[1, :7], _act_temporal_agg(chunks[1, :7], 0.3), rtol=1e-5)
    np.testing.assert_allclose(got[1, 7:], _act_temporal_agg(chunks[1, 7:], 0.3), rtol=1e-5)
    np.testing.assert_allclose(got[:, 0], chunks[:, 0, 0], rtol=1e-6)  # the first step: its own chunk only


def test_a_few_adamw_steps_lower_the_loss(params, batch):
    # measured 20.5 → 1.04 (L1 + 10·KL at one fixed latent draw, without dropout; lr 0 leaves it at 20.5)
    _, before, after = train_steps(CFG, params, batch, steps=30, lr=3e-3)
    assert after < 0.5 * before, (before, after)
