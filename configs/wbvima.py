"""WB-VIMA, the BRS paper's policy: the model configuration.

Two sources disagree on a few numbers, and brs-jax keeps both:

* ``model_config()`` — the **released code** (brs-algo ``main/train/cfg/arch/wbvima.yaml``, read number by
  number in ``wbvima_spec.md`` b): UNet kernel 5, GroupNorm 8 groups, diffusion-step embedding 128,
  proprioception MLP hidden depth 2. These are the defaults of ``brs_jax.networks.ModelConfig``: released
  checkpoints have exactly this architecture (7,501,333 parameters), so they load through
  ``brs_jax.convert``.
* ``PAPER_VALUES`` — the **paper's** appendix tables (``paper.tex``, "Hyperparameters for the UNet models"
  and "… PointNet and the proprioception MLP") where they differ from the code: UNet kernel 2, GroupNorm 5
  groups, diffusion-step embedding 8, proprioception MLP hidden depth 3. ``paper_model_config()`` applies
  them, except the ones no network can be built with (``PAPER_UNBUILDABLE``: 5 groups divide neither the
  64 nor the 128 UNet channels, so GroupNorm cannot be built; the reference code raises too). The even
  kernel 2 is built with "same" padding (0 left, 1 right); the reference's ``padding=k // 2`` would make
  the sequence one step longer and break the residual sum. Every other table value (PointNet 256/2, GELU,
  transformer 256/2 layers/8 heads/dropout 0.1/GEGLU, UNet widths [64, 128], T_o 2, T_a 8, 100 DDPM and
  16 DDIM steps) agrees with the code.

Any field is reachable from the command line as ``model.<field>=value`` (``brs_jax.config``), e.g.
``model.unet_kernel_size=2``. ``get_config()`` wraps this model config with the data and training settings
into the experiment config.

Training (``get_config()``, the released recipe: batch 256, 300k steps)::

    python -m brs_jax.train --config configs/wbvima.py --workdir runs/wbvima data.paths='("data/task.h5",)'

Expected runtime on the 2-core CPU — an estimate, not a run: ``benchmarks/bench_train.py`` measured
9.0–11.8 s per step at batch 256 with 4096 points (two runs, load 3.3–5.8), so 300k steps would take
≈ 31–41 days here. Expected result: not measured (no full run was made); a fresh network starts at
train/loss ≈ 8·21 = 168 (the reference measured 160–190, ``wbvima_spec.md`` b.8), and the quickstart config
shows the loss and the validation L1 falling on the same code.
"""

from __future__ import annotations

import dataclasses
import types

from brs_jax.data import DataConfig
from brs_jax.experiment import ExperimentConfig, TrainConfig
from brs_jax.networks import ModelConfig

# The paper's appendix values that differ from the released code (field → paper value).
PAPER_VALUES: types.MappingProxyType[str, object] = types.MappingProxyType(
    {
        "unet_kernel_size": 2,  # code: 5
        "unet_n_groups": 5,  # code: 8
        "diffusion_step_embed_dim": 8,  # code: 128
        "prop_hidden_depth": 3,  # code: 2
    }
)

# Paper values that describe no buildable network, with the reason; paper_model_config() keeps the code's.
PAPER_UNBUILDABLE: types.MappingProxyType[str, str] = types.MappingProxyType(
    {"unet_n_groups": "GroupNorm with 5 groups cannot split the UNet's 64 and 128 channels"}
)


def model_config() -> ModelConfig:
    """The released code's WB-VIMA (the reference checkpoints' architecture)."""
    return ModelConfig()


def paper_model_config() -> ModelConfig:
    """WB-VIMA with the paper's table values, where a network can be built with them."""
    buildable = {k: v for k, v in PAPER_VALUES.items() if k not in PAPER_UNBUILDABLE}
    return dataclasses.replace(model_config(), **buildable)


def get_config() -> ExperimentConfig:
    """The released code's training recipe around :func:`model_config` (``wbvima_spec.md`` d): batch 256,
    AdamW lr 7e-4 / wd 0.1 on the GPT matrices, 1000 warm-up steps from 5e-6, cosine to 5e-6 at 300k steps,
    clip 1.0, no EMA; data split 90/10 by episode. ``data.paths`` must be given on the command line."""
    return ExperimentConfig(model=model_config(), data=DataConfig(), train=TrainConfig())
