"""ACT on ``lift_box`` on the CPU: the action-chunking-transformer baseline of the paper's main comparison
(Q1), beside WB-VIMA, DP3 (``configs/lift_box_pointcloud_cpu.py``, ``configs/ablation_lift_box.py``) and RGB-DP
(``configs/rgb_dp_lift_box_cpu.py``), on the same demonstrations.

The paper uses "the recommended hyperparameters provided in Zhao et al." (``models/act.py``: CVAE encoder,
ResNet-18 backbone, DETR encoder/decoder, L1 + KL). Kept from Zhao et al.: KL weight 10, latent 32, 8 heads,
dropout 0.1, the feed-forward at 6.25 × the hidden width, weight decay 1e-4 on every parameter, no gradient
clipping, no EMA, one observation step. Reduced or changed, each by measurement (below) or for the reason
given:

* **chunk 20, not 100**: ACT's 100 actions are 2 s at its 50 Hz; the R1 policy runs at 10 Hz, where 100
  actions are 10 s, more than a whole expert episode (83 steps on average, docs/visuomotor.md), so every
  chunk would be mostly padding. 20 actions keep ACT's 2 s, and cost 4.7 × less (3.3 s → 0.71 s a step).
* **1 decoder layer, not 7**: ACT's released code feeds its first decoder layer's output to the action head
  (tonyzhaozh/act#25), so one layer is what its 7-layer decoder trains; 0.71 → 0.49 s a step.
* **2 encoder layers, not 4** (the main and the CVAE encoder each): 0.43–0.67 → 0.26 s a step;
* **hidden width 64** (ACT: 512; feed-forward 400), and ResNet-18's depth at **base width 8** (torchvision:
  64; groups of 8 channels), as RGB-DP's recipe;
* **the head camera only**: ACT runs one backbone pass over all cameras, which needs one image size; the
  head's 40 × 64 ray grid shows the box, the wrists' are 16 × 24;
* **lr 1e-4** (ACT: 1e-5, constant) with the point-cloud recipe's schedule (warm-up 100, cosine to 1e-6 at
  step 6000). Measured on 16 lift_box demonstrations with images (1331 steps, collector seeds 0–15), this
  recipe, 300 steps at batch 32 (lr ≈ constant: cosine over 6000): 1e-5 takes the training L1 from 0.49
  (step 25) to 0.18 and the KL from 5.4 to 1.24; 1e-4 is at 0.17 / 1.0 by step 75 and ends at 0.11 / 0.29.
  1e-5 would also learn, about four times slower; ACT's 1e-5 is for its pretrained 80 M-parameter model
  (backbone too at 1e-5), this one is over 100× smaller and trains its backbone from scratch. 6000 steps at
  batch 32 are 192k samples, more than ACT's ~10k steps at batch 8 (80k).

553,901 parameters. The point-cloud recipe's ``prop_exclude`` (the measured base velocity: docs/visuomotor.md
"What did not work"), so every family reads the same proprioception. Validation every 2000 steps on 8 batches of the 5 %
held-out demonstrations: ``val/act_loss``, ``val/kl`` and ``val/l1`` of the zero-latent chunk.

Train step on fake batches at the head camera's size (median of 10 steps after the compile, 2026-12-17, AMD
EPYC 2 vCPU AVX2 shared with other jobs, load 5–7), beside the point-cloud recipe measured the same way
(134 ms at load 6.4, 107 ms quiet with the loader):

=================================================== ========== ==============
chunk, decoder / encoder layers, ResNet widths       parameters  ms / step
=================================================== ========== ==============
100, 7 / 4, (16, 32, 64, 128): ACT's, hidden 64      1,874,709   3316
the same, dropout 0                                  1,874,709   2188
20, 7 / 4, (16, 32, 64, 128)                         1,869,589    707
20, 1 / 4, (16, 32, 64, 128)                         1,357,621    486
20, 1 / 4, (8, 16, 32, 64)                             828,141    672 (min 432)
20, 1 / 2, (8, 16, 32, 64): this recipe                553,901    260 (min 218)
=================================================== ========== ==============

On the real loader (the 16-demonstration file above, load ≈ 3) the 300 steps of each lr took 51–62 s,
compile included. So even reduced, ACT's step is ≈ 1.9 × the point-cloud recipe's: 6000 steps take ≈ 21 min on a quiet
machine (estimate), more than the ~15 min of the other runs; the paper trains every policy for equal
steps, so the steps are kept. (Dropout alone is a third of ACT's full-size step: its masks are drawn as
uniform floats, ``layers.dropout_keeps``.)

Command (a file from ``python -m brs_jax.sim.collect --task lift_box --episodes 400 --out data/lb_rgb.h5
'pointcloud.rgb_cameras=("head","left_wrist","right_wrist")'``)::

    python -m brs_jax.train --config configs/act_lift_box_cpu.py --workdir runs/act_lb \\
        data.paths='("data/lb_rgb.h5",)'

Runtime: ≈ 21 min of training (estimated from the step time; not yet run end to end). Result: docs/visuomotor.md
"The paper's comparison" (issue 18).
"""

import dataclasses
from pathlib import Path

from brs_jax import config as config_lib
from brs_jax.experiment import ExperimentConfig
from brs_jax.models.act import ACTConfig
from brs_jax.models.resnet import ResNetConfig

WIDTH = 8  # ResNet-18's base width (torchvision's: 64)
HIDDEN = 64  # ACT's: 512

_RECIPE = config_lib.import_config_module(Path(__file__).with_name("lift_box_pointcloud_cpu.py"))


def get_config() -> ExperimentConfig:
    model = ACTConfig(
        cameras=("head",),
        image_size=(40, 64),  # the head camera's ray grid (fake_obs only)
        obs_window=1,
        # The point-cloud recipe's exclusion (the measured base velocity), so all families read the same.
        prop_exclude=_RECIPE.get_config().model.prop_exclude,
        chunk_size=20,
        resnet=ResNetConfig(
            widths=(WIDTH, 2 * WIDTH, 4 * WIDTH, 8 * WIDTH), blocks=(2, 2, 2, 2), group_size=8, out_dim=None
        ),
        hidden_dim=HIDDEN,
        n_heads=8,
        dim_feedforward=HIDDEN * 25 // 4,  # ACT: 3200 = 6.25 × 512
        enc_layers=2,
        dec_layers=1,
        latent_dim=32,
        dropout=0.1,
        kl_weight=10.0,
    )
    recipe = _RECIPE.get_config()
    data = dataclasses.replace(recipe.data, cameras=model.cameras)  # its demonstrations and split
    # The point-cloud recipe's training length, batch and schedule (read from that file so the runs of the
    # comparison never drift apart), with ACT's optimiser where the docstring says, and validation.
    train = dataclasses.replace(
        recipe.train,
        lr=1e-4,
        lr_min=1e-6,
        weight_decay=1e-4,
        grad_clip=0.0,
        ema=False,
        val_every=2000,
        val_batches=8,
    )
    return ExperimentConfig(model=model, data=data, train=train)
