"""The one bridge from a bundle and raw observations (``docs/architecture.md`` §1) to action chunks, used by
the inference server, the simulated evaluation and the hardware process alike.

Three layers, all built from a bundle by :meth:`PolicyCore.from_bundle` (which picks the core of the bundle's
model family, ``Bundle.family``):

* a **core** — pure, jittable, vmappable functions over ``(params, state, raw_obs, keys)`` with a leading
  batch axis B: normalise the observation, keep the history of the previous T_o − 1 steps in a state pytree,
  decode, return the normalised (B, T_a, 21) chunk and its un-normalised parts. No host callbacks, so they
  run inside ``lax.scan`` over a batch of environments; ``reset`` clears the state of the environments that
  ended. Every core has the interface the :class:`Engine` and the evaluator use (``obs_spec``,
  ``point_buckets``, ``init_state``, ``reset``, ``prepare``, ``normalize``, ``act_normalized``,
  ``observe_normalized``, ``act``, ``observe``, ``action_horizon``, ``obs_window``); its state is a pytree
  whose leaves all have the batch axis first and that has a ``count`` (B,) int32 of the observations seen
  this episode (0 = fresh: the next step fills the history).

  - :class:`PolicyCore` (WB-VIMA and its variants): proprioception (``NormStats.normalize_prop``), the point
    cloud (``pointcloud_ops.preprocess_pointcloud`` with the crop box ``norm_stats.pcd_xyz_min/max``) or the
    goal (``NormStats.normalize_goal``); only the newest step is encoded, the previous steps' tokens are kept
    in the :class:`PolicyState`; :meth:`PolicyCore.prepare` computes the sampler's parameter-only constants
    once per checkpoint (``diffusion.sampler_constants``), a typed structure passed beside the params.
  - :class:`ImageCore` (RGB-DP and ACT, ``models.heads``): proprioception and the camera images
    ``rgb/<camera>`` → ``image/<camera>`` (``normalize.normalize_image``); the :class:`WindowState` keeps the
    previous T_o − 1 normalised steps and the family's ``policy_head(cfg).act`` decodes the whole window
    (RGB-DP: DDIM over the flat UNet; ACT: one forward pass, T_o = 1, so no history). With
    ``temporal_ensemble`` (ACT's ``--temporal_agg``, off by default) the state also holds
    ``act.EnsembleBuffer`` and every ``act`` returns a chunk of **one** action, the ensemble of every chunk
    predicted for this step: ``action_horizon`` is 1, so the evaluator's schedule and the robot's chunk
    runner execute it and ask again at the next 10 Hz step, as ACT does (one query per control step).

* :class:`Engine` — the bundle's prepared params and the core's programs compiled ahead of time for each
  (batch bucket, cloud bucket); ``run`` takes a batch of validated numpy observations and the sessions'
  states (a numpy pytree) and returns numpy. The server (``brs_jax.serve``) batches its clients through one.
* :class:`Policy` — one episode on this host over a batch-1 :class:`Engine`: ``act(raw_obs) -> {part:
  (T_a, d)}`` and ``reset()``; raw observations are validated first
  (:func:`brs_jax.observation.validate_observation`), so bad input fails with the field's name.

The evaluator (``brs_jax.evaluate``) calls the core inside its jitted rollout with the plain params, so the
constants are computed inside that program (as they always were there: its recorded tables stay
bit-identical); the engine passes them precomputed.

Episode start: the reference fills its T_o = 2 history with two consecutive reads 0.1 s apart before the
first inference (``wbvima_spec.md`` e.1). Here :meth:`Policy.observe` pushes a read without sampling, so
``observe(o_0); act(o_1)`` is exactly the reference's start. When the first call of an episode is ``act``
(only one observation exists), the missing earlier steps repeat that first observation (its tokens for
WB-VIMA) — what two reads of a robot standing still give.

Randomness: each batch element has its own key, used as is by the sampler
(``diffusion.sample_from_tokens``; the image families' ``act`` on that element alone), so a chunk never
depends on what else is in the batch, and ``fold_in(key, POINTCLOUD_KEY_SALT)`` draws the random
downsampling (``downsample="random"``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from brs_jax import diffusion, layout, networks
from brs_jax.checkpoint import DEFAULT_FAMILY, Bundle, load_bundle
from brs_jax.diffusion import SamplerConstants
from brs_jax.models import act as act_model
from brs_jax.models import heads
from brs_jax.models.act import ACTConfig
from brs_jax.models.rgb_dp import RGBDPConfig
from brs_jax.networks import ModelConfig, Params
from brs_jax.normalize import NormStats, normalize_image
from brs_jax.observation import ObsSpec, validate_observation
from brs_jax.pointcloud_ops import preprocess_pointcloud

log = logging.getLogger("brs_jax.policy")

POINTCLOUD_KEY_SALT = 0x5043  # fold_in constant of the downsampling key ("PC"); the sampler folds 0, 1, 2
MAX_POINTS_FACTOR = 4  # default largest accepted cloud: 4 × the model's N points


class PolicyState(NamedTuple):
    """Per-environment history: the tokens (B, T_o − 1, F, E) of the previous steps, oldest first, and the
    number of observations seen this episode (B,) int32 (0 = fresh: the next step fills the history)."""

    tokens: jax.Array
    count: jax.Array


class WindowState(NamedTuple):
    """An image family's per-environment history (:class:`ImageCore`): the previous T_o − 1 normalised steps
    ``{prop, image/<camera>: (B, T_o − 1, …)}``, oldest first; the observations seen this episode (B,)
    int32; and ACT's temporal-ensembling buffer (``act.EnsembleBuffer``, leaves (B, …)) or ``()``."""

    history: dict[str, jax.Array]
    count: jax.Array
    ensemble: Any


class ActionChunk(NamedTuple):
    """The model's normalised chunk (…, T_a, 21) and its raw parts {ACTION_KEYS: (…, T_a, d)} (grippers as
    the [0, 1] closedness command, see ``NormStats.unnormalize_actions``)."""

    normalized: Any
    parts: dict[str, Any]


def _next_count(count: jax.Array) -> jax.Array:
    return jnp.minimum(count + 1, jnp.iinfo(jnp.int32).max - 1)


class _CoreBase:
    """What every core shares: equality by value (so that policies of equal bundles share compiled code;
    NormStats compares by identity), reset, the raw → chunk wrappers and the proprioception/image part of
    normalisation. Subclasses are frozen dataclasses with ``model`` and ``norm_stats`` fields."""

    model: Any
    norm_stats: NormStats
    cameras: tuple[str, ...]

    def _identity(self) -> tuple:
        names = [f.name for f in dataclasses.fields(self) if f.name != "norm_stats"]  # type: ignore[arg-type]
        stats = json.dumps(self.norm_stats.to_dict(), sort_keys=True, default=str)
        return (type(self).__name__, *(getattr(self, n) for n in names), stats)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _CoreBase) and self._identity() == other._identity()

    def __hash__(self) -> int:
        return hash(self._identity())

    @property
    def history_len(self) -> int:
        return self.model.obs_window - 1

    @property
    def obs_window(self) -> int:
        return self.model.obs_window

    def reset(self, state: Any, where: jax.Array | None = None) -> Any:
        """Clear the state of the elements where ``where`` (B,) is True (all when None)."""
        if where is None:
            return jax.tree.map(jnp.zeros_like, state)
        w = jnp.asarray(where, bool)

        def clear(x: jax.Array) -> jax.Array:
            return jnp.where(w.reshape(-1, *(1,) * (x.ndim - 1)), jnp.zeros_like(x), x).astype(x.dtype)

        return jax.tree.map(clear, state)

    def _normalize_prop_images(self, raw: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
        out = {"prop": self.norm_stats.normalize_prop({k: raw[k] for k in layout.PROP_KEYS})}
        for c in self.cameras:
            out[layout.image_key(c)] = normalize_image(raw[layout.rgb_key(c)], layout.rgb_key(c))
        return out

    # --- raw observation → chunk (each core defines normalize, observe_normalized, act_normalized) ---
    def observe(self, params: Params, state: Any, raw: Mapping[str, jax.Array], keys: jax.Array) -> Any:
        """Push raw observations (B, …) into the history without sampling."""
        return self.observe_normalized(params, state, self.normalize(raw, keys))  # type: ignore[attr-defined]

    def act(
        self, params: Params, state: Any, raw: Mapping[str, jax.Array], keys: jax.Array
    ) -> tuple[ActionChunk, Any]:
        """Raw observations (B, …) and keys (B,) → (the chunk, the next state)."""
        return self.act_normalized(params, state, self.normalize(raw, keys), keys)  # type: ignore[attr-defined]


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyCore(_CoreBase):
    """Pure policy functions for one WB-VIMA model and its normalisation. ``jax.jit(core.act)`` etc.

    Raw observations carry a leading batch axis B: proprioception (B, d) (grippers (B,)), the cloud
    (B, M, 3) xyz float32 / rgb uint8 and an optional (B, M) mask, or the goal (B, G). Clouds with M ≤ N
    (the model's ``num_points``; already downsampled, e.g. by the robot) are cropped and normalised in
    place; larger clouds are cropped and downsampled to N (``downsample``).
    """

    model: ModelConfig
    norm_stats: NormStats
    downsample: Literal["fps", "random"] = "fps"
    # Cameras whose raw images rgb/<camera> the model reads, as image/<camera> (normalize.normalize_image).
    cameras: tuple[str, ...] = ()
    family = DEFAULT_FAMILY  # a class constant, not a field

    def __post_init__(self) -> None:
        if self.downsample not in ("fps", "random"):
            raise ValueError(f"downsample must be 'fps' or 'random', got {self.downsample!r}")
        if self.model.obs_modality == "goal":
            if self.norm_stats.goal is None:
                raise ValueError("a goal-modality model needs NormStats with a goal normalisation")
            if self.norm_stats.goal.width != self.model.goal_dim:
                raise ValueError(
                    f"NormStats.goal has width {self.norm_stats.goal.width}, the model's goal_dim is "
                    f"{self.model.goal_dim}"
                )

    @staticmethod
    def from_bundle(
        bundle: Bundle, downsample: Literal["fps", "random"] = "fps", *, temporal_ensemble: bool = False
    ) -> Core:
        """The core of the bundle's model family: a :class:`PolicyCore` for WB-VIMA, an :class:`ImageCore`
        for RGB-DP and ACT (``temporal_ensemble``: ACT only, see the module docstring)."""
        return core_for(bundle, downsample, temporal_ensemble=temporal_ensemble)

    @property
    def action_horizon(self) -> int:
        """Actions in each chunk ``act`` returns."""
        return self.model.action_horizon

    # --- shapes ---------------------------------------------------------------------------------------
    def obs_spec(self, max_points: int | None = None) -> ObsSpec:
        """The raw-observation contract of this model (clouds of at most ``max_points`` points)."""
        n = self.model.num_points
        return ObsSpec(
            self.model.obs_modality,
            max_points=n * MAX_POINTS_FACTOR if max_points is None else max_points,
            goal_dim=self.model.goal_dim,
            cameras=self.cameras,
        )

    def point_buckets(self, max_points: int) -> tuple[int, ...]:
        """The cloud sizes to compile for clouds of up to ``max_points`` ((0,) for a goal model)."""
        if self.model.obs_modality == "goal":
            return (0,)
        return point_buckets(self.model.num_points, max_points)

    def init_state(self, batch_size: int) -> PolicyState:
        cfg = self.model
        shape = (batch_size, self.history_len, cfg.tokens_per_step, cfg.embed_dim)
        return PolicyState(jnp.zeros(shape, jnp.float32), jnp.zeros((batch_size,), jnp.int32))

    def prepare(self, params: Params) -> SamplerConstants:
        """The sampler's parameter-only constants of ``params``, for a process that samples many times from
        one checkpoint (:class:`Engine`); the same functions compute them, only once."""
        return _prepare(self.model, params)

    # --- normalisation --------------------------------------------------------------------------------
    def normalize(self, raw: Mapping[str, jax.Array], keys: jax.Array) -> dict[str, jax.Array]:
        """Raw observations (B, …) → one normalised model step: prop (B, 21) and xyz/rgb (B, N, 3) or goal
        (B, G) (``docs/architecture.md`` §2 without the T axis), and ``image/<camera>`` (B, H, W, 3) of
        ``cameras``. ``keys`` (B,) are used only by random downsampling."""
        ns, cfg = self.norm_stats, self.model
        out = self._normalize_prop_images(raw)
        if cfg.obs_modality == "goal":
            out["goal"] = ns.normalize_goal(raw[layout.GOAL])
            return out
        xyz = jnp.asarray(raw[layout.POINTCLOUD_XYZ], jnp.float32)
        rgb = jnp.asarray(raw[layout.POINTCLOUD_RGB])
        mask = raw.get(layout.POINTCLOUD_MASK)
        kwargs = {
            "xyz_min": ns.pcd_xyz_min, "xyz_max": ns.pcd_xyz_max, "num_points": cfg.num_points, "pads": cfg.pcd_pads
        }  # fmt: skip
        if self.downsample == "random" and xyz.shape[-2] > cfg.num_points:
            if mask is None:
                mask = jnp.ones(xyz.shape[:-1], bool)

            def one(x: jax.Array, c: jax.Array, m: jax.Array, k: jax.Array) -> tuple:
                k = jax.random.fold_in(k, POINTCLOUD_KEY_SALT)
                return preprocess_pointcloud(x, c, m, method="random", key=k, **kwargs)

            xyz_n, rgb_n, _ = jax.vmap(one)(xyz, rgb, mask, keys)
        else:
            xyz_n, rgb_n, _ = preprocess_pointcloud(xyz, rgb, mask, method="fps", **kwargs)
        out["xyz"], out["rgb"] = xyz_n, rgb_n
        return out

    # --- the token cache ------------------------------------------------------------------------------
    def _window(self, params: Params, state: PolicyState, obs: Mapping[str, jax.Array]) -> jax.Array:
        """(B, T_o, F, E): the history with the newest step's tokens appended; a fresh element's history
        repeats the newest step."""
        new = networks.tokenize(self.model, params, dict(obs))  # (B, F, E)
        fresh = (state.count == 0)[:, None, None, None]
        history = jnp.where(fresh, new[:, None], state.tokens)
        return jnp.concatenate([history, new[:, None]], axis=1)

    @staticmethod
    def _advance(window: jax.Array, state: PolicyState) -> PolicyState:
        return PolicyState(window[:, 1:], _next_count(state.count))

    def observe_normalized(
        self, params: Params, state: PolicyState, obs: Mapping[str, jax.Array]
    ) -> PolicyState:
        """Push a normalised step into the history without sampling."""
        return self._advance(self._window(params, state, obs), state)

    def act_normalized(
        self,
        params: Params,
        state: PolicyState,
        obs: Mapping[str, jax.Array],
        keys: jax.Array,
        constants: SamplerConstants | None = None,
    ) -> tuple[ActionChunk, PolicyState]:
        """Push a normalised step and sample each element's chunk with its own key (``constants``:
        :meth:`prepare`'s, else computed here)."""
        window = self._window(params, state, obs)

        def one(w: jax.Array, k: jax.Array) -> jax.Array:
            return diffusion.sample_from_tokens(self.model, params, w[None], k, constants)[0]

        actions = jax.vmap(one)(window, keys)
        chunk = ActionChunk(actions, self.norm_stats.unnormalize_actions(actions))
        return chunk, self._advance(window, state)


@dataclasses.dataclass(frozen=True, eq=False)
class ImageCore(_CoreBase):
    """Pure policy functions of an image family (RGB-DP, ACT: ``models.heads``) and its normalisation.

    Raw observations (B, …): proprioception and ``rgb/<camera>`` (B, H, W, 3) uint8 of the model's
    ``cameras`` at its ``image_size`` (the env's or robot's cameras must render that size: the encoders run on
    any size, but the model learnt one). ``downsample`` is unused (no point cloud); it is kept so every core
    describes itself alike.
    """

    model: RGBDPConfig | ACTConfig
    norm_stats: NormStats
    temporal_ensemble: bool = False
    downsample: Literal["fps", "random"] = "fps"

    def __post_init__(self) -> None:
        if self.temporal_ensemble and not isinstance(self.model, ACTConfig):
            raise ValueError(f"temporal ensembling is ACT's (--temporal_agg); this is a {self.family} model")

    @property
    def family(self) -> str:
        return heads.policy_head(self.model).family

    @property
    def cameras(self) -> tuple[str, ...]:  # type: ignore[override]
        return tuple(self.model.cameras)

    @property
    def action_horizon(self) -> int:
        """Actions in each chunk ``act`` returns: the model's, or 1 when ensembling."""
        return 1 if self.temporal_ensemble else self.model.action_horizon

    def obs_spec(self, max_points: int | None = None) -> ObsSpec:
        """The raw-observation contract: proprioception and the cameras' images (``max_points`` unused)."""
        return ObsSpec("image", max_points=0, cameras=self.cameras, image_size=tuple(self.model.image_size))

    def point_buckets(self, max_points: int) -> tuple[int, ...]:
        return (0,)

    def _step_shapes(self) -> dict[str, tuple[int, ...]]:
        """One normalised step's arrays without the batch axis."""
        h, w = self.model.image_size
        return {"prop": (layout.PROP_DIM,), **{layout.image_key(c): (h, w, 3) for c in self.cameras}}

    def init_state(self, batch_size: int) -> WindowState:
        history = {
            k: jnp.zeros((batch_size, self.history_len, *shape), jnp.float32)
            for k, shape in self._step_shapes().items()
        }
        ensemble = act_model.ensemble_init(self.model, batch_size) if self.temporal_ensemble else ()
        return WindowState(history, jnp.zeros((batch_size,), jnp.int32), ensemble)

    def prepare(self, params: Params) -> tuple:
        """Nothing: the families' ``act`` take no precomputed constants (``models.heads``)."""
        return ()

    def normalize(self, raw: Mapping[str, jax.Array], keys: jax.Array) -> dict[str, jax.Array]:
        """Raw observations (B, …) → one normalised step: prop (B, 21) and ``image/<camera>`` (B, H, W, 3)
        float32 in [0, 1] (``keys`` unused)."""
        return self._normalize_prop_images(raw)

    def _window(self, state: WindowState, obs: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
        """{name: (B, T_o, …)}: the history with the newest step appended; a fresh element's history repeats
        the newest step."""
        fresh = state.count == 0

        def join(history: jax.Array, new: jax.Array) -> jax.Array:
            new = jnp.asarray(new, jnp.float32)[:, None]
            f = fresh.reshape(-1, *(1,) * (history.ndim - 1))
            return jnp.concatenate([jnp.where(f, new, history), new], axis=1)

        return {k: join(h, obs[k]) for k, h in state.history.items()}

    @staticmethod
    def _advance(window: dict[str, jax.Array], state: WindowState, ensemble: Any) -> WindowState:
        return WindowState({k: v[:, 1:] for k, v in window.items()}, _next_count(state.count), ensemble)

    def observe_normalized(
        self, params: Params, state: WindowState, obs: Mapping[str, jax.Array]
    ) -> WindowState:
        """Push a normalised step into the history without acting (the ensemble is untouched)."""
        return self._advance(self._window(state, obs), state, state.ensemble)

    def act_normalized(
        self,
        params: Params,
        state: WindowState,
        obs: Mapping[str, jax.Array],
        keys: jax.Array,
        constants: Any = None,
    ) -> tuple[ActionChunk, WindowState]:
        """Push a normalised step and decode each element's window with its own key: the family's chunk,
        or with ``temporal_ensemble`` the one ensembled action (B, 1, 21). ``constants`` is unused."""
        window = self._window(state, obs)
        decode = heads.policy_head(self.model).act

        def one(w: dict[str, jax.Array], k: jax.Array) -> jax.Array:
            return decode(self.model, params, {n: x[None] for n, x in w.items()}, k)[0]

        actions = jax.vmap(one)(window, keys)
        ensemble = state.ensemble
        if self.temporal_ensemble:
            action, ensemble = act_model.ensemble_step(self.model, ensemble, actions)
            actions = action[:, None]
        chunk = ActionChunk(actions, self.norm_stats.unnormalize_actions(actions))
        return chunk, self._advance(window, state, ensemble)


Core = PolicyCore | ImageCore  # what PolicyCore.from_bundle returns


def core_for(
    bundle: Bundle, downsample: Literal["fps", "random"] = "fps", *, temporal_ensemble: bool = False
) -> Core:
    """The core of ``bundle``'s model family (``Bundle.family``); see :meth:`PolicyCore.from_bundle`."""
    if bundle.family == DEFAULT_FAMILY:
        if temporal_ensemble:
            raise ValueError("temporal ensembling is ACT's (--temporal_agg); the bundle is a wbvima model")
        return PolicyCore(bundle.model_config, bundle.norm_stats, downsample)
    return ImageCore(bundle.model_config, bundle.norm_stats, temporal_ensemble, downsample)


# --- host-side batching (shared by Policy and the server) ------------------------------------------------
def point_buckets(num_points: int, max_points: int) -> tuple[int, ...]:
    """Compiled cloud sizes: N (clouds of ≤ N points are padded to N), then doubling up to ``max_points``."""
    if max_points < num_points:
        raise ValueError(f"max_points={max_points} is below the model's num_points={num_points}")
    out = [num_points]
    while out[-1] < max_points:
        out.append(min(2 * out[-1], max_points))
    return tuple(out)


def bucket_for(n: int, buckets: tuple[int, ...]) -> int:
    """The smallest bucket ≥ n."""
    for b in buckets:
        if n <= b:
            return b
    raise ValueError(f"{n} exceeds the largest bucket {buckets[-1]}")


def cloud_bucket(obs: Mapping[str, np.ndarray], buckets: tuple[int, ...]) -> int:
    """The compiled cloud size for a validated observation (0 when it has no cloud)."""
    if layout.POINTCLOUD_XYZ not in obs:
        return 0
    return bucket_for(obs[layout.POINTCLOUD_XYZ].shape[0], buckets)


def batch_observations(
    observations: list[Mapping[str, np.ndarray]], modality: str, points: int, batch_size: int
) -> dict[str, np.ndarray]:
    """Validated observations → one (batch_size, …) numpy batch; clouds padded to ``points`` rows with
    mask False, the batch padded by repeating the first observation (its results are discarded). Camera
    images (``rgb/<camera>``, one spec's, so every observation has the same ones) are stacked as they are."""
    if not 0 < len(observations) <= batch_size:
        raise ValueError(f"need 1 to {batch_size} observations, got {len(observations)}")
    rows = list(observations) + [observations[0]] * (batch_size - len(observations))
    images = [layout.rgb_key(c) for c in layout.CAMERAS if layout.rgb_key(c) in rows[0]]
    out = {k: np.stack([o[k] for o in rows]) for k in (*layout.PROP_KEYS, *images)}
    if modality == "image":
        return out
    if modality == "goal":
        out[layout.GOAL] = np.stack([o[layout.GOAL] for o in rows])
        return out
    xyz = np.zeros((batch_size, points, 3), np.float32)
    rgb = np.zeros((batch_size, points, 3), np.uint8)
    mask = np.zeros((batch_size, points), bool)
    for i, o in enumerate(rows):
        m = o[layout.POINTCLOUD_XYZ].shape[0]
        xyz[i, :m] = o[layout.POINTCLOUD_XYZ]
        rgb[i, :m] = o[layout.POINTCLOUD_RGB]
        mask[i, :m] = o.get(layout.POINTCLOUD_MASK, True)
    out[layout.POINTCLOUD_XYZ], out[layout.POINTCLOUD_RGB], out[layout.POINTCLOUD_MASK] = xyz, rgb, mask
    return out


def key_data(key: Any) -> np.ndarray:
    """A PRNG key (typed ``jax.random.key`` or legacy uint32 (2,)) → its (2,) uint32 data."""
    if isinstance(key, jax.Array) and jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    data = np.asarray(key)
    if data.dtype != np.uint32 or data.shape != (2,):
        raise ValueError(
            f"expected a threefry PRNG key (uint32 data of shape (2,)), got {data.dtype} {data.shape}"
        )
    return data


def dummy_observation(spec: ObsSpec) -> dict[str, np.ndarray]:
    """A valid all-zero observation of ``spec`` (compilation and warm-up inputs)."""
    obs: dict[str, np.ndarray] = {k: np.zeros(() if layout.PROP_DIMS[k] == 1 else (layout.PROP_DIMS[k],), np.float32)
                                  for k in layout.PROP_KEYS}  # fmt: skip
    if spec.modality == "goal":
        obs[layout.GOAL] = np.zeros((spec.goal_dim,), np.float32)
    elif spec.modality == "pointcloud":
        obs[layout.POINTCLOUD_XYZ] = np.zeros((1, 3), np.float32)
        obs[layout.POINTCLOUD_RGB] = np.zeros((1, 3), np.uint8)
    if spec.cameras and spec.image_size is None:
        raise ValueError(
            f"ObsSpec.cameras={spec.cameras} without an image_size: programs need one image size"
        )
    for c in spec.cameras:
        obs[layout.rgb_key(c)] = np.zeros((*spec.image_size, 3), np.uint8)  # type: ignore[misc]
    return validate_observation(obs, spec)


# --- compiled programs ----------------------------------------------------------------------------------
_prepare = jax.jit(diffusion.sampler_constants, static_argnums=0)


def _abstract(x: Any) -> jax.ShapeDtypeStruct:
    return x if isinstance(x, jax.ShapeDtypeStruct) else jax.ShapeDtypeStruct(np.shape(x), jnp.result_type(x))


@functools.cache
def _executable(core: PolicyCore, method: str, treedef: Any, specs: tuple) -> Any:
    """``core.<method>`` compiled ahead of time for arguments of these shapes: one per (equal) core, method
    and shapes in this process, shared by every engine of that model (tests and benchmarks build many)."""
    return jax.jit(getattr(core, method)).lower(*jax.tree.unflatten(treedef, specs)).compile()


@dataclasses.dataclass
class BatchResult:
    normalized: np.ndarray | None  # (n, T_a, 21) for infer
    parts: dict[str, np.ndarray] | None
    state: Any  # the sessions' new states: the core's state pytree of numpy arrays, leading axis n
    inference_ms: float
    bucket: int

    @property
    def count(self) -> np.ndarray:
        """(n,) observations in each session's history."""
        return np.asarray(self.state.count)

    def row(self, i: int) -> Any:
        """Session ``i``'s new state (no batch axis)."""
        return jax.tree.map(lambda x: x[i], self.state)


class Engine:
    """A bundle's policy compiled for every (batch bucket, cloud bucket); ``run`` takes numpy, returns numpy.

    Two stages per batch, so that only the small normalisation program is compiled per cloud size:
    ``normalize[(B, M)]`` (crop, downsample, normalise) and ``act[B]`` / ``observe[B]`` (encode the newest
    step with the token cache, sample with the constants :meth:`PolicyCore.prepare` computed at start-up).
    Each program compiles on first use, or all of them ahead of time with :meth:`compile_all` (the server).

    The engine needs of its core only the interface every core has (``obs_spec``, ``point_buckets``,
    ``init_state``, ``prepare``, ``normalize``, ``act_normalized``, ``observe_normalized``): the core of the
    bundle's family (:meth:`PolicyCore.from_bundle`). States travel as numpy pytrees of the core's state
    type with a leading session axis (:meth:`fresh_states`, ``BatchResult.state``).
    """

    def __init__(
        self,
        bundle: Bundle,
        *,
        batch_buckets: Sequence[int] = (1,),
        max_points: int | None = None,
        downsample: Literal["fps", "random"] = "fps",
        temporal_ensemble: bool = False,
    ) -> None:
        self.bundle = bundle
        self.core = PolicyCore.from_bundle(bundle, downsample, temporal_ensemble=temporal_ensemble)
        self.params = bundle.params
        self.constants = jax.block_until_ready(self.core.prepare(bundle.params))
        self.spec = self.core.obs_spec(max_points)
        self.batch_buckets = tuple(batch_buckets)
        self.point_buckets = self.core.point_buckets(self.spec.max_points)
        self.compile_s: dict[str, float] = {}  # seconds per program (~0 when another engine compiled it)
        self._dummy = dummy_observation(self.spec)
        self._normalizers: dict[tuple[int, int], Callable] = {}
        self._steps: dict[tuple[str, int], Callable] = {}

    @classmethod
    def load(cls, path: str, **kwargs: Any) -> Engine:
        """An engine from a bundle directory (``brs_jax.checkpoint.load_bundle``)."""
        return cls(load_bundle(path), **kwargs)

    # --- compilation ----------------------------------------------------------------------------------
    def _program(self, name: str, method: str, *args: Any) -> Callable:
        flat, treedef = jax.tree.flatten(args)
        t = time.perf_counter()
        compiled = _executable(self.core, method, treedef, tuple(_abstract(x) for x in flat))
        self.compile_s[name] = time.perf_counter() - t
        log.info("compiled %s in %.1f s", name, self.compile_s[name])
        return compiled

    def _normalize(self, b: int, m: int) -> Callable:
        if (b, m) not in self._normalizers:
            raw = batch_observations([self._dummy], self.spec.modality, m, b)
            self._normalizers[(b, m)] = self._program(
                f"normalize[B={b},M={m}]", "normalize", raw, self._keys(b)
            )
        return self._normalizers[(b, m)]

    def _step(self, kind: str, b: int) -> Callable:
        if (kind, b) not in self._steps:
            self._steps[(kind, b)] = self._compile_step(kind, b)
        return self._steps[(kind, b)]

    def _compile_step(self, kind: str, b: int) -> Callable:
        state = self.core.init_state(b)
        obs = jax.eval_shape(self.core.normalize, batch_observations([self._dummy], self.spec.modality,
                             self.point_buckets[0], b), self._keys(b))  # fmt: skip
        if kind == "infer":
            args = (self.params, state, obs, self._keys(b), self.constants)
            return self._program(f"act[B={b}]", "act_normalized", *args)
        return self._program(f"observe[B={b}]", "observe_normalized", self.params, state, obs)

    @staticmethod
    def _keys(b: int) -> np.ndarray:
        return np.zeros((b, 2), np.uint32)

    def compile_all(self) -> Engine:
        """Compile every program a request can need now, then run each once (first runs allocate and spin
        up thread pools), so that serving never compiles."""
        for b in self.batch_buckets:
            for m in self.point_buckets:
                self._normalize(b, m)
            self._step("infer", b)
            self._step("observe", b)
        for b in self.batch_buckets:
            for m in self.point_buckets:
                for kind in ("infer", "observe"):
                    self.run(kind, [self._dummy], self.fresh_states(1), self._keys(1), m, bucket=b)
        return self

    # --- running --------------------------------------------------------------------------------------
    def fresh_states(self, n: int) -> Any:
        """``n`` empty sessions' states: the core's state pytree of numpy arrays, leading axis n."""
        return jax.tree.map(np.asarray, self.core.init_state(n))

    def fresh_state(self) -> Any:
        """One empty session's state (no batch axis)."""
        return jax.tree.map(lambda x: x[0], self.fresh_states(1))

    @staticmethod
    def stack_states(states: Sequence[Any]) -> Any:
        """Sessions' states (no batch axis) → one batched state for :meth:`run`."""
        return jax.tree.map(lambda *xs: np.stack(xs), *states)

    def run(
        self,
        kind: str,
        observations: list[Mapping[str, np.ndarray]],
        states: Any,
        keys: np.ndarray,
        points: int,
        *,
        bucket: int | None = None,
    ) -> BatchResult:
        """One batch of ``kind`` ("infer" or "observe") for n ≤ max bucket validated observations of one
        cloud bucket, with the sessions' states (the core's state pytree, leading axis n) and keys (n, 2)
        uint32."""
        n = len(observations)
        b = bucket_for(n, self.batch_buckets) if bucket is None else bucket

        def pad(a: np.ndarray) -> np.ndarray:
            return a if n == b else np.concatenate([a, np.repeat(a[:1], b - n, axis=0)])

        raw = batch_observations(observations, self.spec.modality, points, b)
        state = jax.tree.map(pad, states)
        keys = pad(keys)
        normalize, step = self._normalize(b, points), self._step(kind, b)
        t = time.perf_counter()
        obs = normalize(raw, keys)
        if kind == "infer":
            chunk, new = step(self.params, state, obs, keys, self.constants)
            chunk, new = jax.device_get((chunk, new))
            normalized, parts = chunk.normalized[:n], {k: v[:n] for k, v in chunk.parts.items()}
        else:
            new = jax.device_get(step(self.params, state, obs))
            normalized = parts = None
        ms = 1e3 * (time.perf_counter() - t)
        return BatchResult(normalized, parts, jax.tree.map(lambda x: np.asarray(x[:n]), new), ms, b)


# --- the host-side policy -------------------------------------------------------------------------------
class Policy:
    """One episode of a bundle's policy on this host: ``act(raw_obs) -> {part: (T_a, d)}``, ``reset()``.

    ``raw_obs`` is one step of ``docs/architecture.md`` §1 (numpy). Clouds may have any number of points up
    to ``max_points`` (default 4·N); each cloud-size bucket compiles once, on first use (:meth:`warmup`
    compiles the N-point one ahead). Without a ``key`` each call draws one from the policy's seeded RNG.
    The programs are the server's (a batch-1 :class:`Engine`), for any model family; ``temporal_ensemble``
    (ACT only) makes every ``act`` return one ensembled action, to be called at every 10 Hz step.
    """

    def __init__(
        self,
        bundle: Bundle,
        *,
        downsample: Literal["fps", "random"] = "fps",
        max_points: int | None = None,
        seed: int = 0,
        temporal_ensemble: bool = False,
    ) -> None:
        self.engine = Engine(
            bundle, max_points=max_points, downsample=downsample, temporal_ensemble=temporal_ensemble
        )
        self.bundle, self.core, self.spec = bundle, self.engine.core, self.engine.spec
        self.point_buckets = self.engine.point_buckets
        self._rng = np.random.default_rng(seed)
        self._state = self.engine.fresh_states(1)

    @classmethod
    def load(cls, path: str, **kwargs: Any) -> Policy:
        """A policy from a bundle directory (``brs_jax.checkpoint.load_bundle``)."""
        return cls(load_bundle(path), **kwargs)

    @property
    def steps(self) -> int:
        """Observations pushed into the history this episode."""
        return int(self._state.count[0])

    def reset(self) -> None:
        """Start a new episode (empty history)."""
        self._state = self.engine.fresh_states(1)

    def _run(self, kind: str, raw_obs: Mapping[str, Any], key: Any) -> BatchResult:
        obs = validate_observation(raw_obs, self.spec)
        keys = (key_data(key) if key is not None else self._rng.integers(0, 2**32, 2, dtype=np.uint32))[None]
        res = self.engine.run(kind, [obs], self._state, keys, cloud_bucket(obs, self.point_buckets))
        self._state = res.state
        return res

    def observe(self, raw_obs: Mapping[str, Any], key: Any = None) -> None:
        """Push an observation into the history without sampling (the reference's first read)."""
        self._run("observe", raw_obs, key)

    def step(self, raw_obs: Mapping[str, Any], key: Any = None) -> ActionChunk:
        """Push an observation and sample: the numpy chunk, normalised (T_a, 21) and raw parts (T_a, d)."""
        res = self._run("infer", raw_obs, key)
        assert res.normalized is not None and res.parts is not None
        return ActionChunk(res.normalized[0], {k: v[0] for k, v in res.parts.items()})

    def act(self, raw_obs: Mapping[str, Any], key: Any = None) -> dict[str, np.ndarray]:
        """Push an observation and sample: the raw action parts {ACTION_KEYS: (T_a, d)}."""
        return self.step(raw_obs, key).parts

    def warmup(self, raw_obs: Mapping[str, Any]) -> None:
        """Compile for ``raw_obs``'s cloud size now (one throw-away step; the history is left empty)."""
        self.step(raw_obs)
        self.reset()
