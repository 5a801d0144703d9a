"""A seeded fuzz campaign against the inference server's protocol, shared by ``tests/test_serve_faults.py``
(a few hundred messages) and ``benchmarks/bench_serve.py`` (thousands, ``fuzz_messages_per_s``).

Each message is a valid ``infer`` request with one mutation whose effect is known: the field the server
must name in its ``error`` reply ("" for a frame that is no msgpack map at all), or ``None`` for a request
that is valid however extreme (joints at the edge of their range, clouds of huge finite coordinates), which
must be answered with finite actions.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from typing import Any

import msgpack
import numpy as np

from brs_jax import layout, protocol
from brs_jax.observation import PHYSICAL_RANGES
from tests.test_policy import raw_obs

_F32_MAX = float(np.finfo(np.float32).max)


@dataclasses.dataclass(frozen=True)
class FuzzMessage:
    data: bytes | str  # the frame (a str goes as a text frame)
    field: str | None  # the field the error must name; None: a valid request, answered with actions
    what: str  # the mutation, for failure messages


def _huge(rng: np.random.Generator, size: int | None = None) -> Any:
    """Finite float32 values far outside any physical range, either sign, up to float32's largest."""
    magnitude = np.minimum(10.0 ** rng.uniform(3, 38.6, size), _F32_MAX)
    return (rng.choice([-1.0, 1.0], size) * magnitude).astype(np.float32)


def _pick(rng: np.random.Generator, options: list[Any]) -> Any:
    return options[int(rng.integers(len(options)))]


def fuzz_messages(rng: np.random.Generator, n: int, *, max_points: int) -> Iterator[FuzzMessage]:
    """``n`` messages for a point-cloud model of ``tests.test_policy.TASK`` accepting up to ``max_points``
    points, cycling through every mutation kind, each drawn from ``rng``."""
    prop = list(layout.PROP_KEYS)
    cloud = [layout.POINTCLOUD_XYZ, layout.POINTCLOUD_RGB]

    def request(obs: dict[str, Any], **top: Any) -> dict[str, Any]:
        return {
            "type": "infer",
            "id": int(rng.integers(0, 2**31)),
            "obs": protocol.encode_observation(obs),
        } | top

    def base() -> dict[str, np.ndarray]:
        return raw_obs(rng, int(rng.integers(1, max_points + 1)))

    def pack(msg: Any) -> bytes:
        return msgpack.packb(msg, use_bin_type=True)

    def out_of_range() -> FuzzMessage:
        obs, k = base(), str(rng.choice(prop))
        lo, hi = PHYSICAL_RANGES[k].low, PHYSICAL_RANGES[k].high
        a = np.array(obs[k], np.float32).reshape(-1)
        i = int(rng.integers(len(a)))
        a[i] = _huge(rng) if rng.random() < 0.5 else _pick(rng, [hi[i] + 0.05, lo[i] - 0.05])
        obs[k] = a.reshape(np.shape(obs[k]))
        return FuzzMessage(pack(request(obs)), f"obs/{k}", f"{k}[{i}] = {a[i]:.3g}")

    def non_finite() -> FuzzMessage:
        obs, k = base(), str(rng.choice([*prop, layout.POINTCLOUD_XYZ]))
        a = np.array(obs[k], np.float32)
        a.reshape(-1)[int(rng.integers(a.size))] = _pick(rng, [np.nan, np.inf, -np.inf])
        obs[k] = a
        return FuzzMessage(pack(request(obs)), f"obs/{k}", f"non-finite {k}")

    def wrong_dtype() -> FuzzMessage:
        obs, k = base(), str(rng.choice([*prop, *cloud]))
        dtype = _pick(
            rng, ["int32", "uint8", "bool", "int64"] if k != layout.POINTCLOUD_RGB else ["float32", "int32"]
        )
        obs[k] = np.asarray(obs[k]).astype(dtype)
        return FuzzMessage(pack(request(obs)), f"obs/{k}", f"{k} as {dtype}")

    def wrong_shape() -> FuzzMessage:
        obs, k = base(), str(rng.choice([*prop, *cloud]))
        a = np.asarray(obs[k])
        if k in cloud:
            shape = (a.shape[0], _pick(rng, [2, 4])) if k == layout.POINTCLOUD_XYZ else (a.shape[0] + 1, 3)
        elif k in ("qpos/left_arm", "qpos/right_arm"):
            shape = (int(rng.integers(0, 6)),) if rng.random() < 0.5 else (2, 6)
        elif layout.PROP_DIMS[k] == 1:
            shape = (int(rng.integers(2, 5)),)
        else:
            shape = (layout.PROP_DIMS[k] + _pick(rng, [-1, 1, 2]),)
        obs[k] = np.zeros(shape, a.dtype)
        return FuzzMessage(pack(request(obs)), f"obs/{k}", f"{k} of shape {shape}")

    def too_many_points() -> FuzzMessage:
        obs = raw_obs(rng, max_points + int(rng.integers(1, 64)))
        return FuzzMessage(pack(request(obs)), f"obs/{layout.POINTCLOUD_XYZ}", "too many points")

    def missing_key() -> FuzzMessage:
        obs, k = base(), str(rng.choice([*prop, *cloud]))
        del obs[k]
        return FuzzMessage(pack(request(obs)), f"obs/{k}", f"no {k}")

    def unknown_key() -> FuzzMessage:
        obs, name = base(), f"extra{int(rng.integers(1000))}"
        obs[name] = np.zeros(3, np.float32)
        return FuzzMessage(pack(request(obs)), f"obs/{name}", "unknown obs key")

    def broken_array() -> FuzzMessage:
        obs, k = base(), str(rng.choice([*prop, *cloud]))
        msg = request(obs)
        arr = dict(msg["obs"][k])
        kind = int(rng.integers(6))
        if kind == 0:
            arr["data"] = bytes(arr["data"])[: max(0, len(arr["data"]) - int(rng.integers(1, 4)))]
        elif kind == 1:
            arr["dtype"] = _pick(rng, ["complex64", "float128", "", "object", 7])
        elif kind == 2:
            arr["shape"] = [int(-rng.integers(1, 9))]
        elif kind == 3:
            arr["shape"] = str(arr["shape"])
        elif kind == 4:
            arr.pop(_pick(rng, ["data", "dtype", "shape"]))
        else:
            arr = [0.0] * 4
        msg["obs"][k] = arr
        return FuzzMessage(pack(msg), f"obs/{k}", f"broken array map {kind} for {k}")

    def bad_top_field() -> FuzzMessage:
        field = _pick(rng, ["type", "id", "session", "seq", "key", "obs"])
        bad = _pick(rng, {
            "type": ["launch", "", 3, None],
            "id": ["7", -1, 2.5, True, [1], 2**63],
            "session": [3, "", "s" * (protocol.MAX_SESSION_CHARS + 1), [1]],
            "seq": [-5, "1", 1.5, False],
            "key": [0, "k", protocol.encode_array(np.zeros(3, np.uint32)),
                    protocol.encode_array(np.zeros(2, np.int64))],
            "obs": [[1, 2], "obs", 3],
        }[field])  # fmt: skip
        msg = request(base())
        msg[field] = bad
        if field == "obs" and rng.random() < 0.3:
            del msg["obs"]
        return FuzzMessage(pack(msg), field, f"bad {field} {msg.get(field)!r:.40}")

    def unknown_field() -> FuzzMessage:
        name = f"x{int(rng.integers(1000))}"
        return FuzzMessage(pack(request(base()) | {name: 1}), name, "unknown top-level field")

    def garbled() -> FuzzMessage:
        kind = int(rng.integers(4))
        if kind == 0:
            # 0xc1 is never used by msgpack: random bytes that happen to decode cannot slip in.
            return FuzzMessage(b"\xc1" + rng.bytes(int(rng.integers(0, 200))), "", "random bytes")
        if kind == 1:
            return FuzzMessage(f"text {int(rng.integers(1000))}", "", "text frame")
        if kind == 2:
            return FuzzMessage(pack([1, 2, 3]), "", "a msgpack list")
        data = pack(request(base()))
        return FuzzMessage(data[: int(rng.integers(1, len(data) - 1))], "", "truncated frame")

    def valid_extreme() -> FuzzMessage:
        obs = base()
        for k in prop:  # every value just inside the edge of its accepted range
            lo, hi = PHYSICAL_RANGES[k].low, PHYSICAL_RANGES[k].high
            edge = np.where(rng.random(lo.shape) < 0.5, lo + 1e-3, hi - 1e-3).astype(np.float32)
            obs[k] = edge.reshape(np.shape(obs[k]))
        xyz = obs[layout.POINTCLOUD_XYZ]
        far = rng.random(len(xyz)) < 0.5  # huge finite coordinates: cropped away, never a NaN
        xyz[far] = _huge(rng, (int(far.sum()), 3))
        return FuzzMessage(pack(request(obs)), None, "valid, extreme values")

    kinds: list[Callable[[], FuzzMessage]] = [
        out_of_range, non_finite, wrong_dtype, wrong_shape, too_many_points, missing_key, unknown_key,
        broken_array, bad_top_field, unknown_field, garbled, out_of_range, valid_extreme,
    ]  # fmt: skip
    for i in range(n):
        yield kinds[i % len(kinds)]()


def check_reply(message: FuzzMessage, reply: dict[str, Any]) -> str | None:
    """None if ``reply`` is what ``message`` must get, else what is wrong with it."""
    if message.field is None:
        if reply.get("type") != protocol.ACTIONS:
            return f"{message.what}: expected actions, got {reply}"
        arrays = protocol.decode_arrays({k: reply[k] for k in ("actions", "normalized")}, "")
        values = [arrays["normalized"], *arrays["actions"].values()]
        if not all(np.isfinite(a).all() for a in values):
            return f"{message.what}: non-finite actions"
        return None
    if reply.get("type") != protocol.ERROR:
        return f"{message.what}: expected an error naming {message.field!r}, got {reply.get('type')}"
    codes = (
        (protocol.BAD_MESSAGE,) if message.field == "" else (protocol.BAD_REQUEST, protocol.BAD_OBSERVATION)
    )
    if reply["code"] not in codes:
        return f"{message.what}: code {reply['code']!r}: {reply['message']}"
    if reply["field"] != message.field or not reply["message"]:
        return f"{message.what}: expected field {message.field!r}, got {reply['field']!r}: {reply['message']}"
    return None
