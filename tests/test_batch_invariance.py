"""What holds for a request batched with others (docs/deployment.md, "Batching"): within one compiled batch
size an element's chunk is bit for bit a function of its own observation, history and key — not of the
other elements nor of its position; between batch sizes XLA:CPU picks other kernels, so the float32 roundings
differ (by about 2e-6 in normalised units, bounded here by the 2e-5 the server tests allow)."""

from __future__ import annotations

import jax
import numpy as np

from brs_jax.policy import PolicyCore, batch_observations
from tests.test_policy import raw_obs, tiny_bundle


def test_a_chunk_depends_on_the_batch_size_only_never_on_the_other_elements(rng):
    bundle = tiny_bundle()
    core = PolicyCore.from_bundle(bundle)
    act = jax.jit(core.act)
    obs = [raw_obs(rng) for _ in range(15)]
    keys = np.stack([np.asarray(jax.random.PRNGKey(i)) for i in range(15)])

    def chunks(rows: list[int]) -> np.ndarray:
        raw = batch_observations([obs[i] for i in rows], "pointcloud", 64, len(rows))
        return np.asarray(act(bundle.params, core.init_state(len(rows)), raw, keys[rows])[0].normalized)

    first = chunks(list(range(8)))
    others = chunks([0, *range(8, 15)])  # row 0 among seven other observations
    moved = chunks([3, 1, 2, 0, 4, 5, 6, 7])  # row 0 at position 3
    assert first[0].tobytes() == others[0].tobytes() == moved[3].tobytes()
    alone = np.stack([chunks([i])[0] for i in range(8)])
    np.testing.assert_allclose(first, alone, rtol=0, atol=2e-5)
