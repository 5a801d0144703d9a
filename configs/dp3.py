"""DP3, the paper's point-cloud baseline (paper appendix "Baselines"), as switches of the WB-VIMA code: the same
PointNet without RGB (``use_color=False``, first layer 3→256), the same proprioception MLP, the two
modality features concatenated over the T_o = 2 steps and passed through a fusion MLP with two hidden layers
of 512 (``obs_fusion="concat_mlp"``), and one UNet on the flattened 21-d whole-body action
(``action_decoding="flat"``). The training recipe is the released WB-VIMA one (``configs/wbvima.py``), so
the two differ only in the model.

Command::

    python -m brs_jax.train --config configs/dp3.py --workdir runs/dp3 data.paths='("data/task.h5",)'

The two ablations between DP3 and WB-VIMA are one override each on ``configs/wbvima.py``:
``model.action_decoding=flat`` ("w/o W.B. action denoising") and ``model.obs_fusion=concat_mlp`` ("w/o
multi-modal obs. attention").

Expected runtime on the 2-core CPU: an estimate, not a run. The released recipe is 300k steps at batch 256;
DP3 decodes only the newest observation step with one UNet and runs no transformer, so a step costs less
than WB-VIMA's (``benchmarks/bench_train.py``: 9.0–11.8 s per WB-VIMA step at batch 256 with 4096 points),
still weeks for the full schedule here. Expected result: not measured at this scale; ``configs/ablation_wipe.py``
compares all four variants on the simulated ``wipe_table`` task (docs/ablation.md "Results").
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from brs_jax.config import load_config_file
from brs_jax.experiment import ExperimentConfig
from brs_jax.networks import ModelConfig


def model_config() -> ModelConfig:
    """DP3 at the released WB-VIMA's widths (PointNet 256, proprio MLP 256, UNet [64, 128])."""
    return ModelConfig(action_decoding="flat", obs_fusion="concat_mlp", use_color=False)


def get_config() -> ExperimentConfig:
    """The released training recipe (``configs/wbvima.py``) around :func:`model_config`; ``data.paths``
    must be given on the command line."""
    return dataclasses.replace(load_config_file(Path(__file__).with_name("wbvima.py")), model=model_config())
