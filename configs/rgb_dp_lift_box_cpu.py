"""RGB-DP on ``lift_box`` on the CPU: the image diffusion-policy baseline of the paper's main comparison (Q1),
beside WB-VIMA and DP3 (``configs/lift_box_pointcloud_cpu.py``, ``configs/ablation_lift_box.py``) and ACT
(``configs/act_lift_box_cpu.py``), on the same demonstrations.

The paper's RGB-DP (``models/rgb_dp.py``): per camera a ResNet-18 with GroupNorm and an output layer, the
proprioception MLP, a fusion MLP with two hidden layers of 512, one flat UNet over the 21-d chunk (T_a = 8,
T_o = 2, DDPM 100 / DDIM 16). Trained from scratch (no pretrained weights are reachable here). Reduced for
the 2-core CPU, chosen by measurement (below):

* ResNet-18's depth (stem, 4 stages of 2 BasicBlocks) at **base width 8** (torchvision: 64), GroupNorm
  groups of 8 channels, output layer 64 (paper: 512);
* the DP3 variant's widths of the point-cloud recipe elsewhere: proprio MLP 64, condition 64, UNet (64,),
  step embedding 32; fusion MLP (512, 512) as the paper;
* all three cameras at the simulator's ray-grid sizes (head 40 × 64, wrists 16 × 24; the smallest still
  leaves a 1 × 1 map after the 32× down-sampling).

The point-cloud recipe's ``prop_exclude`` (the measured base velocity, which made WB-VIMA copy its last
command: docs/visuomotor.md "What did not work"), so every family of the comparison reads the same.

1,343,565 parameters. Training as the point-cloud recipe: 6000 steps at batch 32, AdamW lr 1e-3 (warm-up 100,
cosine to 1e-5), EMA 0.995; validation every 2000 steps on 8 batches of the 5 % held-out demonstrations
(``val/diffusion_loss``, ``val/l1`` of DDIM samples).

Train step on fake batches at these image sizes (``PolicyHead`` init/loss through ``brs_jax.train``, median
of 10 steps after the compile; 2026-12-17, AMD EPYC 2 vCPU AVX2, shared with other jobs, load 4–7), against
the point-cloud recipe measured the same way beside it (134 ms at load 6.4; 107 ms quiet with the loader,
docs/visuomotor.md):

============================== ========== =============== ====================
ResNet widths, cameras          parameters  ms / step       6000 steps (est.)
============================== ========== =============== ====================
(8, 16, 32, 64), 3 cameras      1,343,565   165–176 (1.3×)  ≈ 14 min
(16, 32, 64, 128), 3 cameras    2,932,005   431–551 (4.1×)  ≈ 45 min
(16, 32, 64, 128), head only    1,380,229   317–632         ≥ 30 min
============================== ========== =============== ====================

Base width 16 would take three times the point-cloud recipe's training; width 8 keeps every camera and
ResNet-18's depth within the ~15 min a run of the comparison may take here.

Command (a file from ``python -m brs_jax.sim.collect --task lift_box --episodes 400 --out data/lb_rgb.h5
'pointcloud.rgb_cameras=("head","left_wrist","right_wrist")'``)::

    python -m brs_jax.train --config configs/rgb_dp_lift_box_cpu.py --workdir runs/rgb_dp_lb \\
        data.paths='("data/lb_rgb.h5",)'

Runtime: ≈ 14 min of training on a quiet machine (estimated from the step time above; not yet run end to
end). Result: docs/visuomotor.md "The paper's comparison" (issue 18).
"""

import dataclasses
from pathlib import Path

from brs_jax import config as config_lib
from brs_jax import layout
from brs_jax.experiment import ExperimentConfig
from brs_jax.models.resnet import ResNetConfig
from brs_jax.models.rgb_dp import RGBDPConfig

WIDTH = 8  # ResNet-18's base width (torchvision's: 64); the measured choice of the docstring
CAMERAS = layout.CAMERAS

_RECIPE = config_lib.import_config_module(Path(__file__).with_name("lift_box_pointcloud_cpu.py"))


def get_config() -> ExperimentConfig:
    model = RGBDPConfig(
        cameras=CAMERAS,
        image_size=(40, 64),  # the head camera's ray grid (fake_obs only; each encoder takes its camera's)
        resnet=ResNetConfig(
            widths=(WIDTH, 2 * WIDTH, 4 * WIDTH, 8 * WIDTH), blocks=(2, 2, 2, 2), group_size=8, out_dim=64
        ),
        prop_hidden_dim=64,
        prop_out_dim=64,
        cond_dim=64,
        diffusion_step_embed_dim=32,
        unet_down_dims=(64,),
        # The point-cloud recipe's exclusion (the measured base velocity), so all families read the same.
        prop_exclude=_RECIPE.get_config().model.prop_exclude,
    )
    recipe = _RECIPE.get_config()
    data = dataclasses.replace(recipe.data, cameras=model.cameras)  # its demonstrations and split
    # The point-cloud recipe's training (6000 steps, batch 32, schedule, EMA), read from that file so the
    # runs of the comparison never drift apart; plus validation.
    train = dataclasses.replace(recipe.train, val_every=2000, val_batches=8)
    return ExperimentConfig(model=model, data=data, train=train)
