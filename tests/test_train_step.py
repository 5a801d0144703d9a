"""The pure train step, the optimizer and the learning-rate schedule, checked against the reference's formulas
(``wbvima_spec.md`` d) on a toy loss, so each number can be derived by hand."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from brs_jax.experiment import TrainConfig
from brs_jax.train import (
    TrainState,
    jit_train_step,
    lr_schedule,
    make_mesh,
    make_optimizer,
    make_train_step,
)


def test_lr_schedule_is_the_reference_lambda():
    cfg = TrainConfig()
    sched = lr_schedule(cfg)
    f = 5e-6 / 7e-4
    warm = np.linspace(f, 1, 1000)
    for s in (0, 1, 500, 998, 999):
        np.testing.assert_allclose(float(sched(s)), 7e-4 * warm[s], rtol=1e-6)
    assert float(sched(0)) == pytest.approx(5e-6, rel=1e-6)  # the first step uses lr_min, not 0
    for s in (1000, 1001, 150_500, 299_999):
        lam = f + 0.5 * (1 - f) * (1 + np.cos(np.pi * (s - 1000) / 299_000))
        np.testing.assert_allclose(float(sched(s)), 7e-4 * lam, rtol=1e-5)
    for s in (300_000, 400_000):
        np.testing.assert_allclose(float(sched(s)), 5e-6, rtol=1e-6)


def _toy_loss(params, batch, key):
    """Linear regression plus a key-dependent term, so the step's use of the key is visible."""
    pred = batch["x"] @ params["w"]["kernel"] + params["b"]
    noise = 0.01 * jax.random.normal(key, pred.shape)
    loss = jnp.mean((pred + noise - batch["y"]) ** 2)
    return loss, {"mse": loss}


def _toy(rng, scale=1.0):
    params = {
        "w": {"kernel": jnp.asarray(rng.normal(size=(5, 3)), jnp.float32)},
        "b": jnp.zeros((3,), jnp.float32),
    }
    batch = {
        "x": jnp.asarray(rng.normal(size=(8, 5)), jnp.float32),
        "y": jnp.asarray(scale * rng.normal(size=(8, 3)), jnp.float32),
    }
    return params, batch


def _state(params, tx, ema=False):
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=tx.init(params),
        ema_params=params if ema else None,
        rng=jax.random.key_data(jax.random.key(0)),
    )


def test_step_matches_torch_adamw_with_clipping_and_decay_mask(rng):
    cfg = TrainConfig(lr=1e-2, lr_min=1e-3, warmup_steps=3)
    mask = {"w": {"kernel": True}, "b": False}  # decay the matrix only, as the reference's GPT matrices
    tx = make_optimizer(cfg, mask)
    params, batch = _toy(rng, scale=100.0)  # a large target makes the gradient norm exceed the clip
    step = jax.jit(make_train_step(_toy_loss, tx, grad_clip=cfg.grad_clip, lr_fn=lr_schedule(cfg)))
    key = jax.random.key(3)
    state, metrics = step(_state(params, tx), batch, key)

    # By hand: torch clip_grad_norm_, then one torch.optim.AdamW step at lr = lr_min (λ(0) = f).
    grads = jax.grad(lambda p: _toy_loss(p, batch, key)[0])(params)
    norm = float(optax.tree.norm(grads))
    assert norm > 1.0 and float(metrics["grad_norm"]) == pytest.approx(norm, rel=1e-6)
    scale = min(1.0, 1.0 / (norm + 1e-6))
    lr = 1e-3
    assert float(metrics["lr"]) == pytest.approx(lr, rel=1e-6)
    b1, b2, eps, wd = 0.9, 0.999, 1e-8, 0.1
    for path, decay in ((("w", "kernel"), True), (("b",), False)):
        p = np.asarray(params[path[0]][path[1]] if len(path) == 2 else params[path[0]], np.float64)
        g = np.asarray(grads[path[0]][path[1]] if len(path) == 2 else grads[path[0]], np.float64) * scale
        m_hat = (1 - b1) * g / (1 - b1)
        v_hat = (1 - b2) * g**2 / (1 - b2)
        expect = p * (1 - lr * wd * decay) - lr * m_hat / (np.sqrt(v_hat) + eps)
        got = state.params[path[0]][path[1]] if len(path) == 2 else state.params[path[0]]
        np.testing.assert_allclose(np.asarray(got), expect, rtol=1e-5, atol=1e-7)
    assert int(state.step) == 1 and bool(metrics["finite"])


def test_step_is_deterministic_in_the_key_and_keeps_an_ema(rng):
    cfg = TrainConfig(lr=1e-2, lr_min=1e-2, warmup_steps=1)
    tx = make_optimizer(cfg, None)
    params, batch = _toy(rng)
    step = jax.jit(make_train_step(_toy_loss, tx, grad_clip=1.0, ema_decay=0.9))
    s0 = _state(params, tx, ema=True)
    a, _ = step(s0, batch, jax.random.key(1))
    b, _ = step(s0, batch, jax.random.key(1))
    c, _ = step(s0, batch, jax.random.key(2))
    assert all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(jnp.all(x == y)), a.params, b.params)))
    assert not np.array_equal(np.asarray(a.params["b"]), np.asarray(c.params["b"]))
    expect = jax.tree.map(lambda p0, p1: 0.9 * p0 + 0.1 * p1, params, a.params)
    jax.tree.map(
        lambda e, x: np.testing.assert_allclose(np.asarray(e), np.asarray(x), rtol=1e-6), expect, a.ema_params
    )


def test_non_finite_loss_is_flagged(rng):
    tx = make_optimizer(TrainConfig(), None)
    params, batch = _toy(rng)
    batch["y"] = batch["y"].at[0, 0].set(jnp.nan)
    _, metrics = jax.jit(make_train_step(_toy_loss, tx, grad_clip=1.0))(
        _state(params, tx), batch, jax.random.key(0)
    )
    assert not bool(metrics["finite"])


def test_jitted_step_donates_the_old_state(rng):
    tx = make_optimizer(TrainConfig(), None)
    params, batch = _toy(rng)
    mesh = make_mesh()
    step = jit_train_step(make_train_step(_toy_loss, tx, grad_clip=1.0), mesh)
    old = jax.device_put(_state(params, tx), jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    new, _ = step(old, batch, jax.random.key(0))
    assert old.params["w"]["kernel"].is_deleted() and not new.params["w"]["kernel"].is_deleted()
