"""Training checkpoints (orbax ``CheckpointManager``) and the inference bundle.

A training checkpoint is one orbax step directory ``WORKDIR/checkpoints/<step>/`` holding the items

  ``params``       the trained weights                    (pytree of arrays)
  ``ema_params``   their exponential moving average       (only for runs with ``train.ema``)
  ``train_state``  optimizer state, step, base RNG key    (pytree of arrays)
  ``config``       the resolved experiment config          (JSON)
  ``norm_stats``   the normalisation statistics            (JSON, ``NormStats.to_dict``)
  ``loader``       where the data loader stands            (JSON; the loader is step-addressable)
  ``metrics``      validation metrics, for "best" tracking  (JSON, written by orbax when present)

Saves are asynchronous and atomic (orbax writes a temporary directory and renames it when complete), the
last ``keep`` steps and the ``keep_best`` steps with the lowest validation L1 survive.

An inference **bundle** is a separate orbax directory with only what a policy needs: params (EMA params when
trained with EMA), the model config, the ``NormStats`` and a format version. The server and the evaluator
load it through :func:`load_bundle` and never see optimizer state.

Model families: the config's type is the family (``models.heads``: ``ModelConfig`` = WB-VIMA and its
variants, ``RGBDPConfig``, ``ACTConfig``). A bundle names it in ``meta.family`` and is restored into that
config type; a bundle without the field (every bundle written before the image baselines) is WB-VIMA. A
training checkpoint stores the experiment config as plain JSON without a family, so :func:`export_bundle`
restores its model section as the one family whose fields it has (WB-VIMA first: old runs stay WB-VIMA) —
the rule ``ExperimentConfig``'s own ``model`` union follows.
"""

from __future__ import annotations

import dataclasses
import datetime
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from brs_jax import config as config_lib
from brs_jax.models import heads
from brs_jax.normalize import NormStats

ITEM_PARAMS = "params"
ITEM_EMA = "ema_params"
ITEM_TRAIN_STATE = "train_state"
ITEM_CONFIG = "config"
ITEM_NORM_STATS = "norm_stats"
ITEM_LOADER = "loader"
ARRAY_ITEMS = (ITEM_PARAMS, ITEM_EMA, ITEM_TRAIN_STATE)
JSON_ITEMS = (ITEM_CONFIG, ITEM_NORM_STATS, ITEM_LOADER)
BEST_METRIC = "val/l1"  # lower is better, as the reference's ModelCheckpoint on val/l1

BUNDLE_FORMAT = "brs_jax.Bundle"
BUNDLE_VERSION = 1
DEFAULT_FAMILY = "wbvima"  # the family of a bundle whose meta names none (written before families existed)


class CheckpointError(RuntimeError):
    """A missing, incomplete or incompatible checkpoint or bundle."""


def checkpoint_dir(workdir: str | Path) -> Path:
    return Path(workdir).absolute() / "checkpoints"


def _registry() -> ocp.handlers.DefaultCheckpointHandlerRegistry:
    registry = ocp.handlers.DefaultCheckpointHandlerRegistry()
    for name in ARRAY_ITEMS:
        registry.add(name, ocp.args.StandardSave)
        registry.add(name, ocp.args.StandardRestore)
    for name in JSON_ITEMS:
        registry.add(name, ocp.args.JsonSave)
        registry.add(name, ocp.args.JsonRestore)
    return registry


def _best_metric(metrics: Mapping[str, Any]) -> float:
    return float(metrics[BEST_METRIC])


def abstract_tree(tree: Any, sharding: jax.sharding.Sharding) -> Any:
    """``ShapeDtypeStruct``s of ``tree``'s leaves placed with ``sharding``: the restore target of a pytree."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=sharding), tree)


class CheckpointStore:
    """The orbax manager of one workdir's checkpoints, with the item names above."""

    def __init__(
        self,
        workdir: str | Path,
        *,
        keep: int = 3,
        keep_best: int = 1,
        async_save: bool = True,
        read_only: bool = False,
    ) -> None:
        if keep < 1:
            raise CheckpointError(
                f"keep must be >= 1 (the latest checkpoint is needed to resume), got {keep}"
            )
        self.directory = checkpoint_dir(workdir)
        if read_only and not self.directory.is_dir():
            raise CheckpointError(f"{self.directory} does not exist: no checkpoints in workdir {workdir!s}")
        self._track_best = keep_best > 0
        policies = [ocp.checkpoint_managers.LatestN(n=keep)]
        if self._track_best:  # without best tracking orbax would log a "tracked_metric" warning every save
            policies.append(
                ocp.checkpoint_managers.BestN(
                    get_metric_fn=_best_metric,
                    reverse=True,
                    n=keep_best,
                    keep_checkpoints_without_metrics=False,
                )
            )
        policy = ocp.checkpoint_managers.AnyPreservationPolicy(policies)
        options = ocp.CheckpointManagerOptions(
            best_fn=_best_metric if self._track_best else None,
            best_mode="min",
            preservation_policy=None if read_only else policy,
            enable_async_checkpointing=async_save,
            read_only=read_only,
            create=not read_only,
            cleanup_tmp_directories=not read_only,  # half-written saves of a killed run
        )
        self._mngr = ocp.CheckpointManager(self.directory, options=options, handler_registry=_registry())

    # --- queries ------------------------------------------------------------------------------------
    def all_steps(self) -> list[int]:
        return sorted(self._mngr.all_steps())

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def best_step(self) -> int | None:
        """The step with the lowest ``val/l1`` among those that ran validation (None if none did, or if
        this store was opened with ``keep_best=0``)."""
        return self._mngr.best_step() if self._track_best else None

    def has_item(self, step: int, name: str) -> bool:
        return (self.directory / str(step) / name).is_dir()

    def _check_step(self, step: int) -> None:
        if step not in self._mngr.all_steps():
            raise CheckpointError(
                f"{self.directory} has no checkpoint of step {step}; available steps: {self.all_steps()}"
            )

    # --- save / restore -----------------------------------------------------------------------------
    def save(
        self,
        step: int,
        arrays: Mapping[str, Any],
        json_items: Mapping[str, Any],
        metrics: Mapping[str, float] | None = None,
    ) -> bool:
        """Start an (asynchronous) save of ``step``; False if that step is already saved.

        The device-to-host copy happens before this returns, so the caller may donate the arrays right away.
        """
        if step in self._mngr.all_steps():
            return False
        args = {k: ocp.args.StandardSave(v) for k, v in arrays.items()}
        args |= {k: ocp.args.JsonSave(v) for k, v in json_items.items()}
        saved = self._mngr.save(
            step,
            args=ocp.args.Composite(**args),
            metrics=None if metrics is None else {k: float(v) for k, v in metrics.items()},
            force=True,
        )
        return bool(saved)

    def restore_arrays(self, step: int, targets: Mapping[str, Any]) -> dict[str, Any]:
        """Restore array items into ``targets`` (pytrees of ``ShapeDtypeStruct`` with shardings)."""
        self._check_step(step)
        missing = [k for k in targets if not self.has_item(step, k)]
        if missing:
            raise CheckpointError(f"checkpoint {self.directory / str(step)} lacks the items {missing}")
        restored = self._mngr.restore(
            step, args=ocp.args.Composite(**{k: ocp.args.StandardRestore(t) for k, t in targets.items()})
        )
        return {k: restored[k] for k in targets}

    def restore_single_device(self, step: int, name: str) -> Any:
        """Restore one array item onto this process's first device, whatever mesh it was saved from."""
        self._check_step(step)
        if not self.has_item(step, name):
            raise CheckpointError(f"checkpoint {self.directory / str(step)} has no item {name!r}")
        meta = self._mngr.item_metadata(step)[name]
        meta = getattr(meta, "tree", meta)
        device = jax.sharding.make_single_device_sharding(jax.local_devices()[0])
        target = jax.tree.map(
            lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=device),
            meta,
            is_leaf=lambda m: hasattr(m, "shape") and hasattr(m, "dtype"),
        )
        return self.restore_arrays(step, {name: target})[name]

    def saved_metrics(self) -> dict[int, tuple[float, dict[str, float]]]:
        """The validation metrics saved with each checkpoint, by step: (save time, {name: value})."""
        out = {}
        for step in self.all_steps():
            metrics = self._mngr.metrics(step)
            if metrics:
                t = (self.directory / str(step)).stat().st_mtime
                out[step] = (t, {k: float(v) for k, v in metrics.items()})
        return out

    def read_json(self, step: int, name: str) -> Any:
        self._check_step(step)
        if not self.has_item(step, name):
            raise CheckpointError(f"checkpoint {self.directory / str(step)} has no item {name!r}")
        return self._mngr.restore(step, args=ocp.args.Composite(**{name: ocp.args.JsonRestore()}))[name]

    def wait(self) -> None:
        """Block until every started save is durable on disk."""
        self._mngr.wait_until_finished()

    def close(self) -> None:
        self._mngr.close()


# --- inference bundle ------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Bundle:
    """Everything a policy needs and nothing a trainer needs.

    ``params`` are jax arrays on this process's first device after :func:`load_bundle`; ``model_config`` is
    any family's config (:data:`brs_jax.models.heads.PolicyConfig`); ``meta`` is free-form JSON provenance
    (step, whether the params are EMA, the full experiment config, ...) plus ``format``, ``version`` and
    ``family`` once saved.
    """

    params: Any
    model_config: heads.PolicyConfig
    norm_stats: NormStats
    meta: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def family(self) -> str:
        """The model family (``heads.policy_head(model_config).family``)."""
        return heads.policy_head(self.model_config).family


def _bundle_checkpointer() -> ocp.Checkpointer:
    return ocp.Checkpointer(ocp.CompositeCheckpointHandler())


def save_bundle(path: str | Path, bundle: Bundle, *, overwrite: bool = False) -> Path:
    """Write ``bundle`` as an orbax directory at ``path`` (atomically: temp directory + rename)."""
    path = Path(path).absolute()
    if path.exists() and not overwrite:
        raise CheckpointError(f"{path} already exists; choose another path or pass overwrite=True (--force)")
    meta = dict(bundle.meta) | {"format": BUNDLE_FORMAT, "version": BUNDLE_VERSION, "family": bundle.family}
    params = jax.device_get(bundle.params)  # host numpy: the bundle does not remember the trainer's mesh
    _bundle_checkpointer().save(
        path,
        args=ocp.args.Composite(
            params=ocp.args.StandardSave(params),
            model_config=ocp.args.JsonSave(config_lib.to_dict(bundle.model_config)),
            norm_stats=ocp.args.JsonSave(bundle.norm_stats.to_dict()),
            meta=ocp.args.JsonSave(meta),
        ),
        force=overwrite,
    )
    return path


def load_bundle(path: str | Path) -> Bundle:
    """Load a bundle written by :func:`save_bundle`; errors name the path and what is wrong with it."""
    path = Path(path).absolute()
    if not (path / "meta").is_dir() or not (path / "params").is_dir():
        raise CheckpointError(
            f"{path} is not a brs_jax bundle (expected the orbax items meta/ and params/); "
            "make one with `python -m brs_jax.export --workdir RUN --out BUNDLE`"
        )
    ckptr = _bundle_checkpointer()
    r = ckptr.restore(
        path,
        args=ocp.args.Composite(
            meta=ocp.args.JsonRestore(),
            model_config=ocp.args.JsonRestore(),
            norm_stats=ocp.args.JsonRestore(),
        ),
    )
    meta = dict(r["meta"])
    if meta.get("format") != BUNDLE_FORMAT:
        raise CheckpointError(f"{path}: meta.format is {meta.get('format')!r}, expected {BUNDLE_FORMAT!r}")
    if meta.get("version") != BUNDLE_VERSION:
        raise CheckpointError(
            f"{path}: bundle version {meta.get('version')!r} is not supported by this brs_jax "
            f"(expected {BUNDLE_VERSION}); re-export it from the training workdir"
        )
    family = meta.get("family", DEFAULT_FAMILY)
    try:
        cls = heads.config_class(family)
    except ValueError as e:
        raise CheckpointError(f"{path}: meta.family: {e} (a newer brs_jax wrote this bundle?)") from e
    try:
        model_config = config_lib.from_dict(cls, r["model_config"], "model_config")
    except config_lib.ConfigError as e:
        raise CheckpointError(f"{path}: {e} (meta.family is {family!r}: a {cls.__name__})") from e
    norm_stats = NormStats.from_dict(r["norm_stats"], where=f"{path}/norm_stats")
    host = ckptr.restore(path, args=ocp.args.Composite(params=ocp.args.StandardRestore()))["params"]
    params = jax.device_put(host, jax.local_devices()[0])
    return Bundle(params=params, model_config=model_config, norm_stats=norm_stats, meta=meta)


def model_config_from_dict(d: Mapping[str, Any], where: str = "model") -> heads.PolicyConfig:
    """A model config stored as JSON without its family: the first family (``heads.HEADS`` order, WB-VIMA
    first) whose config takes exactly these fields. Raises :class:`CheckpointError` with each family's
    objection when none does."""
    errors = []
    for cls in heads.HEADS:
        try:
            return config_lib.from_dict(cls, d, where)
        except (config_lib.ConfigError, TypeError, ValueError) as e:  # unknown fields, or a failed check
            errors.append(f"{cls.__name__}: {e}")
    raise CheckpointError(f"{where} is the config of no model family: " + "; ".join(errors))


def export_bundle(
    workdir: str | Path,
    out: str | Path,
    *,
    ema: bool | None = None,
    step: int | None = None,
    overwrite: bool = False,
) -> Bundle:
    """Make a bundle from a training checkpoint: the latest one unless ``step`` is given; EMA params when
    the run kept them unless ``ema=False``. Only the chosen params item is read, never the optimizer state.
    """
    store = CheckpointStore(workdir, read_only=True)
    try:
        if step is None:
            step = store.latest_step()
            if step is None:
                raise CheckpointError(f"no finished checkpoint in {store.directory}")
        has_ema = store.has_item(step, ITEM_EMA) if step in store.all_steps() else False
        if ema is None:
            ema = has_ema
        elif ema and not has_ema:
            raise CheckpointError(
                f"checkpoint {store.directory / str(step)} has no EMA params (the run had train.ema=False); "
                "export with --no-ema"
            )
        experiment = store.read_json(step, ITEM_CONFIG)
        model_config = model_config_from_dict(
            experiment["model"], f"{store.directory / str(step)}/{ITEM_CONFIG}: model"
        )
        norm_stats = NormStats.from_dict(
            store.read_json(step, ITEM_NORM_STATS), where=f"step {step} norm_stats"
        )
        params = store.restore_single_device(step, ITEM_EMA if ema else ITEM_PARAMS)
    finally:
        store.close()
    meta = {
        "step": int(step),
        "ema": bool(ema),
        "workdir": str(Path(workdir).absolute()),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "experiment_config": experiment,
    }
    bundle = Bundle(params=params, model_config=model_config, norm_stats=norm_stats, meta=meta)
    save_bundle(out, bundle, overwrite=overwrite)
    return bundle
