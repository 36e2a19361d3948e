"""bin/train --config configs/tiny.py --workdir runs/tiny  (about 1 minute on 2 CPU cores)

The smallest configuration that exercises every part: the test suite's model. A ResNet-18 at 1/8
width, a 1 + 2 layer transformer of width 32, 64x64 images of synthetic fruit.
"""

from transpose_jax.config import default_config


def get_config():
    c = default_config()
    c.model.update(
        num_classes=5, num_queries=6, backbone_depth=18, backbone_width=8, d_model=32,
        num_heads=2, num_encoder_layers=1, num_decoder_layers=2, ffn_dim=64, dropout=0.0,
    )  # fmt: skip
    c.depth.update(
        backbone_depth=18, backbone_width=8, fpn_dim=16, compressed_channels=8, max_depth=2.0
    )
    c.data.update(
        root="data/fruit_tiny", num_images=(16, 4, 4), render_size=(64, 64), image_size=(64, 64),
        max_objects=4, num_points=64, batch_size=2, prefetch=1,
    )  # fmt: skip
    c.optimizer.update(lr=1e-3, warmup_steps=0, clip_norm=1.0, backbone_lr_mult=1.0)
    c.train.update(
        stage="both", steps=20, log_every=5, eval_every=10, checkpoint_every=10, plot_every=10
    )
    c.eval.update(batch_size=2, num_plot_frames=4)
    return c
