"""Training WB-VIMA (and the image baselines RGB-DP and ACT): the pure train step, data-parallel sharding,
validation and the loop behind ``python -m brs_jax.train --config configs/X.py --workdir DIR [path=value ...]``
(the experiment config it trains is ``brs_jax.experiment.ExperimentConfig``; the model config's family,
``models.heads.policy_head``, gives the init, loss, actions and weight-decay mask, and the data windows'
shape, :func:`model_windows`).

The optimisation is the released code's (``wbvima_spec.md`` d): the family's loss (WB-VIMA's DDPM
noise-prediction loss, ``diffusion.loss``), gradients clipped to global norm 1 with torch's
``1/(‖g‖ + 1e-6)`` factor, AdamW with betas (0.9, 0.999), eps 1e-8 and weight decay 0.1 where the family's
mask says (WB-VIMA: the GPT block matrices only, ``networks.weight_decay_mask``), and a learning rate that
starts at 5e-6, rises linearly to 7e-4 over 1000 steps and follows a cosine back to 5e-6 at step 300k (the
config files change these numbers). An EMA of the weights is optional.

Every random number comes from keys derived from ``(train.seed, step)``, the loader is step-addressable and the
checkpoint holds the optimizer state, so a resumed run is bitwise the run that was never interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from brs_jax import config as config_lib
from brs_jax import diffusion
from brs_jax.checkpoint import (
    BEST_METRIC,
    ITEM_CONFIG,
    ITEM_EMA,
    ITEM_LOADER,
    ITEM_NORM_STATS,
    ITEM_PARAMS,
    ITEM_TRAIN_STATE,
    Bundle,
    CheckpointError,
    CheckpointStore,
    abstract_tree,
)
from brs_jax.data import DataConfig, DataError, TrainLoader
from brs_jax.experiment import ExperimentConfig, TrainConfig, load_experiment
from brs_jax.metrics import MetricsWriter, write_config
from brs_jax.models.heads import policy_head
from brs_jax.normalize import NormStats, NormStatsError

DATA_AXIS = "data"
# Independent key streams folded into the run's base key.
_INIT_STREAM, _TRAIN_STREAM, _VAL_STREAM = 0, 1, 2


# --- resume rules and evaluation hooks -----------------------------------------------------------------
# Fields that may change when a run is resumed: they steer logging, saving and evaluation, not the
# parameters' trajectory. Anything else differing from the checkpoint's config refuses the resume.
RESUMABLE_FIELDS = frozenset(
    {
        "train.num_steps",
        "train.log_every",
        "train.val_every",
        "train.val_batches",
        "train.checkpoint_every",
        "train.keep",
        "train.keep_best",
        "train.async_checkpoint",
        "data.cache_dir",
        "data.prefetch",
        "data.progress",
        "eval.every",
        "eval.hooks",
    }
)

# An evaluation callback: (step, inference bundle) -> scalar metrics.
EvalHook = Callable[[int, Bundle], Mapping[str, float]]


def resume_conflicts(saved: Mapping[str, Any], current: ExperimentConfig) -> list[str]:
    """The config fields (as ``path: saved -> current``) that forbid resuming ``saved`` with ``current``."""
    return [d for d in config_lib.diff(saved, current) if d.partition(":")[0] not in RESUMABLE_FIELDS]


# --- learning rate and optimizer -----------------------------------------------------------------------
def lr_schedule(cfg: TrainConfig) -> optax.Schedule:
    """The reference's ``LambdaLR``: lr·λ(s) with f = lr_min/lr, λ = linspace(f, 1, warmup) during warm-up,
    then f + ½(1 − f)(1 + cos(π (s − warmup)/(cosine_steps − warmup))), then f."""
    f = cfg.lr_min / cfg.lr
    warm, end = cfg.warmup_steps, cfg.cosine_steps

    def schedule(count: jax.Array) -> jax.Array:
        s = jnp.asarray(count, jnp.float32)
        ramp = f + (1.0 - f) * s / max(warm - 1, 1)
        cosine = f + 0.5 * (1.0 - f) * (1.0 + jnp.cos(jnp.pi * (s - warm) / (end - warm)))
        return cfg.lr * jnp.where(s < warm, ramp, jnp.where(s < end, cosine, f))

    return schedule


def make_optimizer(cfg: TrainConfig, weight_decay_mask: Any) -> optax.GradientTransformation:
    """AdamW as ``torch.optim.AdamW`` (decoupled decay ``p ← p(1 − lr·wd)``) with the schedule above."""
    return optax.adamw(
        lr_schedule(cfg),
        b1=cfg.betas[0],
        b2=cfg.betas[1],
        eps=cfg.eps,
        weight_decay=cfg.weight_decay,
        mask=weight_decay_mask,
    )


# --- train state and step ------------------------------------------------------------------------------
@struct.dataclass
class TrainState:
    """Everything a train step reads and writes (a pytree; replicated on the mesh)."""

    step: jax.Array  # int32 scalar: optimizer updates done
    params: Any
    opt_state: Any
    ema_params: Any  # None when the run keeps no EMA
    rng: jax.Array  # uint32 key data of the run's base key; step keys are folded from it


def step_key(rng: jax.Array, step: int) -> jax.Array:
    """The key of train step ``step`` (0-based): a pure function of the base key and the step."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.wrap_key_data(rng), _TRAIN_STREAM), step)


LossFn = Callable[[Any, Any, jax.Array], tuple[jax.Array, Mapping[str, jax.Array]]]


def make_train_step(
    loss_fn: LossFn,
    tx: optax.GradientTransformation,
    *,
    grad_clip: float,
    ema_decay: float | None = None,
    lr_fn: optax.Schedule | None = None,
) -> Callable[[TrainState, Any, jax.Array], tuple[TrainState, dict[str, jax.Array]]]:
    """The pure train step ``(state, batch, key) -> (state, metrics)`` for ``loss_fn(params, batch, key) ->
    (loss, metrics)``. Metrics are the loss function's plus ``loss``, ``grad_norm`` (before clipping),
    ``lr`` (when ``lr_fn`` is given) and ``finite`` (loss and gradient norm are finite)."""

    def train_step(state: TrainState, batch: Any, key: jax.Array) -> tuple[TrainState, dict[str, jax.Array]]:
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, key)
        grad_norm = optax.tree.norm(grads)
        if grad_clip > 0:
            # torch.nn.utils.clip_grad_norm_: scale by min(1, c / (‖g‖ + 1e-6)).
            scale = jnp.minimum(1.0, grad_clip / (grad_norm + 1e-6))
            grads = jax.tree.map(lambda g: g * scale.astype(g.dtype), grads)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = state.ema_params
        if ema_decay is not None:
            ema = jax.tree.map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, ema, params)
        metrics = dict(aux) | {
            "loss": loss,
            "grad_norm": grad_norm,
            "finite": jnp.isfinite(loss) & jnp.isfinite(grad_norm),
        }
        if lr_fn is not None:
            metrics["lr"] = lr_fn(state.step)
        new = state.replace(step=state.step + 1, params=params, opt_state=opt_state, ema_params=ema)
        return new, metrics

    return train_step


# --- devices and sharding ------------------------------------------------------------------------------
def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D data-parallel mesh over ``devices`` (default: every device of every process)."""
    devices = list(jax.devices() if devices is None else devices)
    return Mesh(np.array(devices), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def jit_train_step(train_step: Callable, mesh: Mesh) -> Callable:
    """``train_step`` jitted with the state (and key) replicated, the batch split on its first axis, and the
    old state's buffers donated to the new one."""
    repl = replicated(mesh)
    return jax.jit(
        train_step,
        in_shardings=(repl, batch_sharding(mesh), repl),
        out_shardings=(repl, repl),
        donate_argnums=0,
    )


def put_batch(batch: Mapping[str, Any], sharding: NamedSharding, global_batch_size: int) -> Any:
    """This process's slice of a batch (numpy) → global arrays sharded on the first axis."""
    return jax.tree.map(
        lambda x: jax.make_array_from_process_local_data(sharding, x, (global_batch_size, *np.shape(x)[1:])),
        batch,
    )


@dataclasses.dataclass(frozen=True)
class Programs:
    """The jitted programs of one experiment on one mesh (shared by the loop and the benchmark)."""

    init: Callable[[jax.Array], TrainState]  # base-key data -> fresh state, replicated on the mesh
    abstract_state: Callable[[jax.Array], TrainState]  # the same, as ShapeDtypeStructs (restore targets)
    step: Callable[[TrainState, Any, jax.Array], tuple[TrainState, dict[str, jax.Array]]]


def build_programs(cfg: ExperimentConfig, mesh: Mesh) -> Programs:
    """The init and train step of ``cfg.model``'s family (``models.heads.policy_head``: its init, loss and
    weight-decay mask; WB-VIMA's are ``networks.init``, ``diffusion.loss``, ``networks.weight_decay_mask``)
    under the reference optimizer."""
    tc = cfg.train
    head = policy_head(cfg.model)
    params_shape = jax.eval_shape(lambda k: head.init(cfg.model, k), jax.random.key(0))
    tx = make_optimizer(tc, head.weight_decay_mask(params_shape))

    def init_state(rng: jax.Array) -> TrainState:
        params = head.init(cfg.model, jax.random.fold_in(jax.random.wrap_key_data(rng), _INIT_STREAM))
        return TrainState(
            step=jnp.zeros((), jnp.int32),
            params=params,
            opt_state=tx.init(params),
            ema_params=params if tc.ema else None,
            rng=rng,
        )

    def loss_fn(params: Any, batch: Any, key: jax.Array) -> tuple[jax.Array, Mapping[str, jax.Array]]:
        return head.loss(cfg.model, params, batch, key, train=True)

    step = make_train_step(
        loss_fn, tx, grad_clip=tc.grad_clip, ema_decay=tc.ema_decay if tc.ema else None, lr_fn=lr_schedule(tc)
    )
    return Programs(
        init=jax.jit(init_state, out_shardings=replicated(mesh)),
        abstract_state=lambda rng: jax.eval_shape(init_state, rng),
        step=jit_train_step(step, mesh),
    )


# --- validation ----------------------------------------------------------------------------------------
# Each family's validation loss under its own name (WB-VIMA's and RGB-DP's is the DDPM loss).
VAL_LOSS_NAME = {"wbvima": "diffusion_loss", "rgb_dp": "diffusion_loss", "act": "act_loss"}


def make_val_step(model_cfg: Any) -> Callable:
    """``(params, batch, key) -> sums`` of one batch, weighted by its number of real actions so that
    :func:`validate` can average over batches exactly: the family's loss with ``train=False``
    (:data:`VAL_LOSS_NAME`; ACT adds its ``kl``) and the L1 of the actions the policy would take
    (``diffusion.chunk_l1``, normalised space). WB-VIMA's L1 is the reference's (``diffusion.l1_metrics``,
    sampled chunks of every decoded obs step); RGB-DP's and ACT's is of ``act``'s chunk for the newest step
    (DDIM samples, ACT's zero-latent chunk), the step their losses train."""
    head = policy_head(model_cfg)
    loss_name = VAL_LOSS_NAME[head.family]

    def val_step(params: Any, batch: Mapping[str, Any], key: jax.Array) -> dict[str, jax.Array]:
        loss_key, sample_key = jax.random.split(key)
        loss, aux = head.loss(model_cfg, params, batch, loss_key, train=False)
        sums = {loss_name: loss} | ({"kl": aux["kl"]} if "kl" in aux else {})
        if head.family == "wbvima":
            mask = jnp.asarray(batch["pad_mask"], bool)[:, -model_cfg.decoded_steps :]
            l1 = diffusion.l1_metrics(model_cfg, params, batch, sample_key)
        else:
            pred = head.act(model_cfg, params, batch["obs"], sample_key)  # (B, T_a, 21), the newest step
            mask = jnp.asarray(batch["pad_mask"], bool)[:, -1]
            l1 = diffusion.chunk_l1(pred, jnp.asarray(batch["actions"], jnp.float32)[:, -1], mask)
        count = jnp.sum(mask.astype(jnp.float32))
        return {"count": count} | {k: v * count for k, v in (sums | l1).items()}

    return val_step


def validate(val_step: Callable, params: Any, batches: Iterator[Any], key: jax.Array) -> dict[str, float]:
    """``val/<loss>`` (:data:`VAL_LOSS_NAME`), the reference's ``val/l1_<key>`` and their sum ``val/l1``, as
    means over every real (unpadded) action of the validation batches. Batch ``i`` always gets the key
    ``fold_in(key, i)``, so numbers of different steps differ only by the params."""
    total: dict[str, float] = {}
    for i, batch in enumerate(batches):
        sums = jax.device_get(val_step(params, batch, jax.random.fold_in(key, i)))
        for k, v in sums.items():
            total[k] = total.get(k, 0.0) + float(v)
    count = total.pop("count", 0.0)
    if count == 0:
        raise ValueError("validation saw no real actions (empty split or all-padded batches)")
    return {f"val/{k}": v / count for k, v in total.items()}


# --- the loop ------------------------------------------------------------------------------------------
class TrainingDiverged(RuntimeError):
    """The loss or the gradient norm became NaN/inf; the run stopped before saving the bad state."""


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns."""

    state: TrainState  # on the mesh, after the last completed step
    step: int
    interrupted: bool  # stopped by SIGINT/SIGTERM (a checkpoint of `step` was saved)
    norm_stats: NormStats
    workdir: Path


def load_hooks(cfg: ExperimentConfig, workdir: Path) -> list[EvalHook]:
    """Instantiate ``cfg.eval.hooks``: ``"module:factory"`` strings, ``factory(cfg, workdir) -> EvalHook``."""
    hooks = []
    for spec in cfg.eval.hooks:
        module_name, _, attr = spec.partition(":")
        if not module_name or not attr:
            raise config_lib.ConfigError(f"eval.hooks entry {spec!r} must look like 'package.module:factory'")
        try:
            factory = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as e:
            raise config_lib.ConfigError(f"eval.hooks entry {spec!r} cannot be imported: {e}") from e
        hooks.append(factory(cfg, workdir))
    return hooks


def _state_items(state: TrainState) -> dict[str, Any]:
    items = {
        ITEM_PARAMS: state.params,
        ITEM_TRAIN_STATE: {"step": state.step, "opt_state": state.opt_state, "rng": state.rng},
    }
    if state.ema_params is not None:
        items[ITEM_EMA] = state.ema_params
    return items


def _state_from_items(items: Mapping[str, Any]) -> TrainState:
    ts = items[ITEM_TRAIN_STATE]
    return TrainState(
        step=ts["step"],
        params=items[ITEM_PARAMS],
        opt_state=ts["opt_state"],
        ema_params=items.get(ITEM_EMA),
        rng=ts["rng"],
    )


def _check_resume(
    store: CheckpointStore, step: int, cfg: ExperimentConfig, norm_stats: NormStats, loader_state: Mapping
) -> None:
    where = store.directory / str(step)
    conflicts = resume_conflicts(store.read_json(step, ITEM_CONFIG), cfg)
    if conflicts:
        raise CheckpointError(
            f"{where} belongs to another config; these fields differ (checkpoint -> now):\n  "
            + "\n  ".join(conflicts)
            + "\nUse the checkpoint's config (its config.json) or start a new workdir."
        )
    saved_stats = NormStats.from_dict(store.read_json(step, ITEM_NORM_STATS), where=f"{where}/norm_stats")
    saved_stats.check_compatible(norm_stats, f"the normalisation of {where} and of the data now")
    saved_loader = store.read_json(step, ITEM_LOADER)
    changed = sorted(k for k in loader_state if k != "next_step" and saved_loader.get(k) != loader_state[k])
    if changed:
        raise CheckpointError(
            f"{where}: the training data changed (loader was {saved_loader}, now {dict(loader_state)}); "
            f"{changed} must match for step numbers to address the same batches"
        )


class _StopFlag:
    """Turns SIGINT/SIGTERM into a request to save and stop after the current step; a second Ctrl-C quits."""

    def __init__(self, say: Callable[[str], None]) -> None:
        self.requested = False
        self._say = say
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True
        self._say(f"{signal.Signals(signum).name}: saving a checkpoint after this step, then stopping")

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)


class _Validator:
    """Validation on the held-out episodes: the same batches and keys every time (``val_batches`` of them)."""

    def __init__(self, cfg: ExperimentConfig, mesh: Mesh, norm_stats: NormStats, rng: jax.Array) -> None:
        tc = cfg.train
        self.loader = TrainLoader(
            cfg.data, tc.batch_size, "val", jax.process_index(), jax.process_count(), norm_stats=norm_stats
        )
        per_pass = self.loader.steps_per_epoch
        self.num_batches = per_pass if tc.val_batches <= 0 else min(tc.val_batches, per_pass)
        self.batch_size = tc.batch_size
        self.sharding = batch_sharding(mesh)
        repl = replicated(mesh)
        self.fn = jax.jit(
            make_val_step(cfg.model), in_shardings=(repl, self.sharding, repl), out_shardings=repl
        )
        self.key = jax.random.fold_in(jax.random.wrap_key_data(rng), _VAL_STREAM)

    def __call__(self, params: Any) -> dict[str, float]:
        batches = (
            put_batch(self.loader.batch(i), self.sharding, self.batch_size) for i in range(self.num_batches)
        )
        return validate(self.fn, params, batches, self.key)

    def close(self) -> None:
        self.loader.close()


def _check_family(cfg: ExperimentConfig) -> None:
    """What a model family other than WB-VIMA needs of the run: the cameras it reads in the batches, and no
    evaluation hooks yet (their bundles go through the policy bridge, which runs WB-VIMA models only)."""
    family = policy_head(cfg.model).family
    if family == "wbvima":
        return
    cameras = getattr(cfg.model, "cameras", ())
    if tuple(cfg.data.cameras) != tuple(cameras):
        raise config_lib.ConfigError(
            f"data.cameras={cfg.data.cameras}: the {family} model reads the images of {cameras} "
            f"(model.cameras); set data.cameras={list(cameras)}"
        )
    if cfg.eval.every > 0 and cfg.eval.hooks:
        raise config_lib.ConfigError(
            f"model family {family!r}: evaluation hooks run WB-VIMA bundles only so far (eval.hooks="
            f"{list(cfg.eval.hooks)}); set eval.every=0 (validation, train.val_every, runs every family)"
        )


def model_windows(cfg: ExperimentConfig) -> ExperimentConfig:
    """``cfg`` with the data windows its model reads: ``data.obs_window`` and ``data.action_horizon`` set to
    the model's ``obs_window`` and ``action_horizon`` (ACT's is its ``chunk_size``), so one window code
    path (``data.windows``) serves every family, and ``data.pcd_pads`` to the point-cloud model's
    ``pcd_pads``. The model decides: a data value that is neither the model's nor ``DataConfig``'s default
    contradicts it and is refused."""
    defaults = DataConfig()
    changes = {}
    for name in ("obs_window", "action_horizon", "pcd_pads"):
        want, got = getattr(cfg.model, name, getattr(defaults, name)), getattr(cfg.data, name)
        if got == want:
            continue
        if got != getattr(defaults, name):
            raise config_lib.ConfigError(
                f"data.{name}={got}, but the {policy_head(cfg.model).family} model reads {want} "
                f"({type(cfg.model).__name__}.{name}); the data windows follow the model: leave data.{name} "
                f"at its default or set it to {want}"
            )
        changes[name] = want
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, **changes)) if changes else cfg


def train(
    cfg: ExperimentConfig,
    workdir: str | Path,
    *,
    resume: bool = False,
    hooks: Sequence[EvalHook] = (),
    devices: Sequence[jax.Device] | None = None,
) -> TrainResult:
    """Train ``cfg`` in ``workdir`` (created if needed); ``resume=True`` continues from its latest checkpoint.

    ``hooks`` are added to those named in ``cfg.eval.hooks``; ``devices`` restricts the mesh (default: all).
    Raises :class:`TrainingDiverged` on a non-finite loss and ``CheckpointError`` for a workdir holding
    another run. SIGINT/SIGTERM save a checkpoint and return with ``interrupted=True``.
    """
    _check_family(cfg)
    cfg = model_windows(cfg)  # before anything reads cfg.data or saves the config
    tc = cfg.train
    workdir = Path(workdir).absolute()
    mesh = make_mesh(devices)
    if tc.batch_size % mesh.size:
        raise config_lib.ConfigError(
            f"train.batch_size={tc.batch_size} must be divisible by the number of devices ({mesh.size})"
        )
    hooks = [*load_hooks(cfg, workdir), *hooks]
    primary = jax.process_index() == 0
    workdir.mkdir(parents=True, exist_ok=True)

    with contextlib.ExitStack() as cleanup:
        loader = cleanup.enter_context(
            TrainLoader(cfg.data, tc.batch_size, "train", jax.process_index(), jax.process_count())
        )
        norm_stats = loader.norm_stats
        # The loader is a pure function of (data.seed, step), so its position is the step; these must not
        # change under a resumed run, or the same step would address another batch.
        loader_state = {
            "batch_size": tc.batch_size,
            "num_windows": loader.num_windows,
            "steps_per_epoch": loader.steps_per_epoch,
        }
        store = CheckpointStore(workdir, keep=tc.keep, keep_best=tc.keep_best, async_save=tc.async_checkpoint)
        cleanup.callback(store.close)
        latest = store.latest_step()
        if latest is not None and not resume:
            raise CheckpointError(
                f"{workdir} already holds checkpoints (latest step {latest}); pass --resume to continue "
                "that run or choose another --workdir"
            )
        if latest is not None:
            _check_resume(store, latest, cfg, norm_stats, loader_state)

        programs = build_programs(cfg, mesh)
        base_rng = jax.random.key_data(jax.random.key(tc.seed))
        if latest is None:
            state = programs.init(base_rng)
        else:
            targets = abstract_tree(_state_items(programs.abstract_state(base_rng)), replicated(mesh))
            state = _state_from_items(store.restore_arrays(latest, targets))
        start = int(state.step)
        validator = None
        if tc.val_every > 0:
            validator = _Validator(cfg, mesh, norm_stats, state.rng)
            cleanup.callback(validator.close)

        saved = store.saved_metrics() if primary and latest is not None else None  # to repair a damaged CSV
        writer = MetricsWriter(
            workdir, start_step=start, total_steps=tc.num_steps, enabled=primary, saved_metrics=saved
        )
        cleanup.callback(writer.close)
        if primary:
            write_config(workdir, cfg)
            norm_stats.save(str(workdir / "norm_stats.json"))
        platform = mesh.devices.flat[0].platform
        writer.message(
            f"data parallel over {mesh.size} {platform} device(s) in {jax.process_count()} process(es): "
            f"batch {tc.batch_size} = {tc.batch_size // mesh.size} per device"
        )
        if latest is not None:
            writer.message(f"resuming {workdir} from step {latest}")
        json_items = {ITEM_CONFIG: config_lib.to_dict(cfg), ITEM_NORM_STATS: norm_stats.to_dict()}
        sharding = batch_sharding(mesh)

        def inference_params(s: TrainState) -> Any:
            return s.ema_params if tc.ema else s.params

        def save(s: TrainState, n: int, metrics: Mapping[str, float] | None = None) -> None:
            loader_item = {ITEM_LOADER: loader_state | {"next_step": n}}
            store.save(n, _state_items(s), json_items | loader_item, metrics)

        pending: tuple[int, dict] | None = None

        def drain() -> None:
            """Fetch the metrics of the step in flight; stop on a non-finite loss before anything is saved."""
            nonlocal pending
            if pending is None:
                return
            n, device_metrics = pending
            pending = None
            m = jax.device_get(device_metrics)
            if not bool(m.pop("finite")):
                store.wait()
                good = store.latest_step()
                raise TrainingDiverged(
                    f"non-finite loss at step {n} (loss={float(m['loss'])}, "
                    f"grad_norm={float(m['grad_norm'])}); stopped without saving it. Last good checkpoint: "
                    + (f"step {good} in {store.directory}" if good is not None else "none")
                )
            writer.progress(n, float(m["loss"]))
            if n % tc.log_every == 0 or n == tc.num_steps:
                writer.write(n, {f"train/{k}": v for k, v in m.items()})

        interrupted = False
        batches = loader.iterate(start)
        with _StopFlag(writer.message) as stop:
            for s in range(start, tc.num_steps):
                data_step, host_batch = next(batches)
                if data_step != s:
                    raise RuntimeError(f"the loader yielded step {data_step} where step {s} was expected")
                batch = put_batch(host_batch, sharding, tc.batch_size)
                state, metrics = programs.step(state, batch, step_key(state.rng, s))
                drain()  # the previous step's metrics, while this step keeps the devices busy
                n = s + 1
                pending = (n, metrics)
                do_val = validator is not None and (n % tc.val_every == 0 or n == tc.num_steps)
                do_eval = bool(hooks) and cfg.eval.every > 0 and n % cfg.eval.every == 0
                do_save = n % tc.checkpoint_every == 0 or n == tc.num_steps or do_val or stop.requested
                if do_val or do_eval or do_save:
                    drain()
                val_metrics = None
                if do_val:
                    val_metrics = validator(inference_params(state))
                    writer.write(n, val_metrics)
                    loss_key = f"val/{VAL_LOSS_NAME[policy_head(cfg.model).family]}"
                    writer.message(
                        f"step {n}: {BEST_METRIC} {val_metrics[BEST_METRIC]:.4g}, "
                        f"{loss_key} {val_metrics[loss_key]:.4g}"
                    )
                if do_save:  # before the hooks, so that a failing evaluation loses no training
                    save(state, n, val_metrics)
                if do_eval:
                    # A copy: the state's buffers are donated to the next step, a hook may keep its bundle.
                    params = jax.tree.map(jnp.copy, inference_params(state))
                    meta = {"step": n, "ema": tc.ema, "source": "train"}
                    bundle = Bundle(params, cfg.model, norm_stats, meta)
                    for hook in hooks:
                        writer.write(n, {f"eval/{k}": float(v) for k, v in hook(n, bundle).items()})
                if stop.requested:  # it may have come during validation or a hook
                    if not do_save:
                        drain()
                        save(state, n)
                    interrupted = True
                    break
            drain()
        store.wait()
    step = int(state.step)
    if interrupted and primary:
        print(
            f"stopped at step {step}; checkpoint saved in {store.directory}; continue with --resume",
            file=sys.stderr,
        )
    return TrainResult(
        state=state, step=step, interrupted=interrupted, norm_stats=norm_stats, workdir=workdir
    )


# --- command line --------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m brs_jax.train",
        description="Train WB-VIMA (jitted DDPM training, data-parallel over all devices, orbax checkpoints).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(
            "examples:\n"
            "  python -m brs_jax.train --config configs/synthetic.py --workdir runs/synthetic \\\n"
            "      data.paths='(\"runs/synthetic.h5\",)'\n"
            "  python -m brs_jax.train --config configs/wbvima.py --workdir runs/shelves \\\n"
            "      data.paths='(\"data/shelves.h5\",)' train.batch_size=64\n"
            "  python -m brs_jax.train --config configs/wbvima.py --workdir runs/shelves --resume\n\n"
            "The workdir receives config.json, norm_stats.json, metrics.csv, TensorBoard events\n"
            "(tensorboard --logdir WORKDIR) and checkpoints/<step>/. Export a bundle with\n"
            "python -m brs_jax.export --workdir WORKDIR --out BUNDLE."
        ),
    )
    p.add_argument("--config", required=True, help="experiment file under configs/ defining get_config()")
    p.add_argument("--workdir", required=True, help="directory for checkpoints, logs and the resolved config")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from the workdir's latest checkpoint (refused if its config differs from this one)",
    )
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the resolved config as JSON and exit without training",
    )
    p.add_argument(
        "--distributed",
        action="store_true",
        help="multi-host run: call jax.distributed.initialize() (cluster auto-detection, or the three flags below)",
    )
    p.add_argument("--coordinator", help="with --distributed: address host:port of process 0")
    p.add_argument("--num-processes", type=int, help="with --distributed: number of processes (hosts)")
    p.add_argument("--process-id", type=int, help="with --distributed: this process's index, 0-based")
    p.add_argument(
        "overrides",
        nargs="*",
        metavar="path=value",
        help="override any config field, e.g. train.batch_size=64 model.unet_down_dims=(32,64); "
        "an unknown path is an error that lists the valid ones",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    # Intermixed: overrides may come before, between and after the flags (e.g. after --resume).
    args = build_parser().parse_intermixed_args(argv)
    if args.distributed:
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    from absl import logging as absl_logging

    from brs_jax.compile_cache import enable_compilation_cache

    absl_logging.set_verbosity(absl_logging.ERROR)  # orbax logs every save at WARNING
    if jax.process_count() == 1:
        # Not across processes: there process 0 loads the train step from the persistent cache while the
        # others compile it, and the first gloo all-reduce then waits forever (found 2026-12-17).
        enable_compilation_cache()
    try:
        cfg = load_experiment(args.config, args.overrides)
    except (config_lib.ConfigError, ValueError) as e:  # ModelConfig/DataConfig checks raise ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.print_config:
        print(config_lib.to_json(cfg))
        return 0
    try:
        result = train(cfg, args.workdir, resume=args.resume)
    except (CheckpointError, TrainingDiverged, config_lib.ConfigError, DataError, NormStatsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 130 if result.interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
