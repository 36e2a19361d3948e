"""bin/train --config configs/fruit_long.py --workdir runs/fruit_long  (not yet run: estimated 8-10 h on 2 CPU cores; a GPU job)

The synthetic fruit data at 240x320 with a larger model and schedule, for the paper's fruit
numbers (Table III: ADD 85.30, ADD-S 90.79): 6,000 training images, a full-width ResNet-18, a
3 + 3 layer pre-norm transformer of width 256 with the demo's encoder query selection and
dilated last stage (see ``fruit_synthetic.py``), 20,000 steps of batch 8 (27 epochs) with warmup and cosine
decay. Converted DETR weights (``--config.train.init_detector=DIR``, README "Convert PyTorch
weights") need DETR's own query and norm settings: ``--config.model.query_selection=learned
--config.model.pre_norm=False``.
"""

from transpose_jax.config import default_config


def get_config():
    c = default_config()
    c.model.update(
        num_classes=5, num_queries=10, backbone_depth=18, backbone_width=64, d_model=256,
        num_heads=8, num_encoder_layers=3, num_decoder_layers=3, ffn_dim=1024, dropout=0.1,
        dilation=True, pre_norm=True, query_selection="encoder",
    )  # fmt: skip
    c.depth.update(backbone_depth=18, backbone_width=64, fpn_dim=128, max_depth=2.0)
    c.data.update(
        root="data/fruit_long", preset="fruit", num_images=(6000, 300, 600),
        render_size=(240, 320), image_size=(240, 320), max_objects=6, num_points=1000,
        batch_size=8,
    )  # fmt: skip
    c.optimizer.update(
        lr=2e-4, warmup_steps=500, clip_norm=0.1, backbone_lr_mult=1.0, frozen_patterns=()
    )
    c.train.update(stage="both", steps=20000, checkpoint_every=1000, eval_every=2000)
    return c
