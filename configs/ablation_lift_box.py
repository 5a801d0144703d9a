"""The paper's simulated ablation on the point-cloud task ``lift_box``: WB-VIMA against its two ablations and
DP3, each trained with 3 seeds on the same demonstrations and evaluated on the same 100 closed-loop episodes.

The base is the visuomotor recipe (``configs/lift_box_pointcloud_cpu.py``, read from that file so the two
never drift apart); the variants are switches of one model (docs/model.md "Variant switches"), as in
``configs/ablation_wipe.py``, and here DP3 also drops the cloud's color, as DP3 does:

============== ================= ============== ========= ==========================================
variant        action_decoding   obs_fusion     use_color paper name
============== ================= ============== ========= ==========================================
``dp3``        flat              concat_mlp     False     DP3
``no_attn``    autoregressive    concat_mlp     True      "w/o multi-modal obs. attention"
``no_ar``      flat              attention      True      "w/o W.B. action denoising"
``wbvima``     autoregressive    attention      True      WB-VIMA
============== ================= ============== ========= ==========================================

Command (collects ``DEMOS`` expert demonstrations once with seed 0 unless ``--data`` names them, then trains
and evaluates every variant × seed; resumable across sessions, rerun the same command to continue)::

    python -m brs_jax.ablation --config configs/ablation_lift_box.py --out runs/ablation_lift_box \\
        [--data runs/lift_box/data/lift_box.h5]

Runtime: one recipe training per run (12 in all) plus one evaluator compile per variant; the measured
times and the result are in docs/visuomotor.md "Ablation".
"""

from __future__ import annotations

import types
from pathlib import Path

from brs_jax import config as config_lib
from brs_jax.experiment import ExperimentConfig

_RECIPE = config_lib.import_config_module(Path(__file__).with_name("lift_box_pointcloud_cpu.py"))

TASK = "lift_box"
DEMOS = _RECIPE.get_job().demos
SEEDS = (0, 1, 2)
EVAL_EPISODES = 100
EVAL_BATCH = 50

VARIANTS: types.MappingProxyType[str, tuple[str, ...]] = types.MappingProxyType(
    {
        "dp3": ("model.action_decoding=flat", "model.obs_fusion=concat_mlp", "model.use_color=false"),
        "no_attn": ("model.obs_fusion=concat_mlp",),
        "no_ar": ("model.action_decoding=flat",),
        "wbvima": (),
    }
)
LABELS: types.MappingProxyType[str, str] = types.MappingProxyType(
    {
        "dp3": "DP3",
        "no_attn": "WB-VIMA w/o multi-modal attention",
        "no_ar": "WB-VIMA w/o AR decoding",
        "wbvima": "WB-VIMA",
    }
)


def get_config() -> ExperimentConfig:
    """The recipe, quiet and keeping one checkpoint per run (12 runs share the disk)."""
    return config_lib.apply_overrides(
        _RECIPE.get_config(), ["data.progress=false", "train.keep=1", "train.keep_best=0"]
    )
