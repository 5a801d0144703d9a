"""The paper's simulated ablation on ``wipe_table``: WB-VIMA against its two ablations and DP3, each trained
with 5 seeds on the same demonstrations and evaluated with 100 closed-loop rollouts (paper Fig. "Simulation
ablation results for wiping table").

The four variants are switches of one model (``brs_jax.networks.ModelConfig``, docs/model.md "Variant
switches"), as the released code defines its baselines (``wbvima_spec.md``; paper appendix "Baselines"):

============== ================= ============== ==================================================
variant        action_decoding   obs_fusion     paper name
============== ================= ============== ==================================================
``wbvima``     autoregressive    attention      WB-VIMA
``no_ar``      flat              attention      "w/o W.B. action denoising" (= DP + attention)
``no_attn``    autoregressive    concat_mlp     "w/o multi-modal obs. attention"
``dp3``        flat              concat_mlp     vanilla diffusion policy (DP3's fusion MLP 512-512)
============== ================= ============== ==================================================

``wipe_table`` is state-based (``obs_modality="goal"``: the hand goal replaces the point cloud), so DP3's
``use_color=False`` has nothing to switch off here; ``configs/dp3.py`` is DP3 on point clouds.

The scale is small, picked by measurement to fit 20 trainings and 20 evaluations into well under an hour on
the 2-core CPU (docs/ablation.md "Choosing the scale"): embedding 64, a one-level UNet of width 64 per head,
batch 32, EMA 0.995, ``NUM_STEPS`` steps. Everything else is the released model.

Command (collects ``DEMOS`` expert demonstrations once with seed 0, then trains and evaluates every variant
× seed; resumable, rerun the same command to continue)::

    python -m brs_jax.ablation --config configs/ablation_wipe.py --out runs/ablation_wipe

One variant alone, through the ordinary trainer::

    python -m brs_jax.sim.collect --task wipe_table --episodes 400 --out data/wipe400.h5
    python -m brs_jax.train --config configs/ablation_wipe.py --workdir runs/no_ar \
        data.paths='("data/wipe400.h5",)' model.action_decoding=flat

Expected runtime (measured 2026-12-13 on the 2-core CPU at load 4–8 from other work): 54 min wall for all
20 runs (demos reused; collecting them takes ≈ 2 min more); on a quiet machine the 20 trainings alone are
≈ 17 min (back-to-back train steps at batch 32: WB-VIMA 49 ms, no_attn 23, no_ar 19, dp3 13), plus one
evaluator compile per variant (≈ 1–2.5 min each, cached on disk afterwards) and ≈ 15 s per 100 rollouts.
Expected result (success of every variant over 100 episodes, mean ± std over the 5 seeds, the paper's claims
checked): docs/ablation.md "Results".
"""

from __future__ import annotations

import types

from brs_jax.data import DataConfig
from brs_jax.experiment import ExperimentConfig, TrainConfig
from brs_jax.networks import ModelConfig

TASK = "wipe_table"
DEMOS = 400  # expert demonstrations, collected once (episodes 0 … DEMOS − 1) and shared by every run
SEEDS = (0, 1, 2, 3, 4)  # train.seed and data.seed of the five runs of each variant
EVAL_EPISODES = 100  # closed-loop rollouts per run, the same episodes for every run (evaluate's seeds)
EVAL_BATCH = 50  # environments simulated together by the evaluator
NUM_STEPS = 2000

# variant -> model overrides (path=value, the command line's syntax), in the paper figure's order.
VARIANTS: types.MappingProxyType[str, tuple[str, ...]] = types.MappingProxyType(
    {
        "dp3": ("model.action_decoding=flat", "model.obs_fusion=concat_mlp"),
        "no_attn": ("model.obs_fusion=concat_mlp",),
        "no_ar": ("model.action_decoding=flat",),
        "wbvima": (),
    }
)
LABELS: types.MappingProxyType[str, str] = types.MappingProxyType(
    {
        "dp3": "DP3 (vanilla DP)",
        "no_attn": "WB-VIMA w/o multi-modal attention",
        "no_ar": "WB-VIMA w/o AR decoding",
        "wbvima": "WB-VIMA",
    }
)


def get_config() -> ExperimentConfig:
    """The ablation's WB-VIMA (the ``wbvima`` variant); ``data.paths`` is set by ``brs_jax.ablation``."""
    model = ModelConfig(
        obs_modality="goal",
        embed_dim=64,
        prop_hidden_dim=64,
        goal_hidden_dim=64,
        n_head=4,
        diffusion_step_embed_dim=32,
        unet_down_dims=(64,),
    )
    data = DataConfig(val_fraction=0.05, progress=False)  # the task spec comes from the demo file
    train = TrainConfig(
        num_steps=NUM_STEPS,
        batch_size=32,
        lr=1e-3,
        lr_min=1e-5,
        warmup_steps=100,
        cosine_steps=NUM_STEPS,
        ema=True,
        ema_decay=0.995,
        log_every=50,
        val_every=0,
        checkpoint_every=500,
        keep=1,
        keep_best=0,
    )
    return ExperimentConfig(model=model, data=data, train=train)
