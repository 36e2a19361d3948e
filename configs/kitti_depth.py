"""bin/train --config configs/kitti_depth.py --workdir runs/kitti_depth --config.data.root=/path/to/kitti  (a GPU job)

The Depth Estimation Network alone on KITTI (the paper's Table I): the official depth layout
(``<root>/<split>/<drive>/proj_depth/groundtruth/image_02/*.png`` beside the raw images) with the
Eigen split lists, a ResNet-101 FPN with CARAFE upsampling, L1 + Sobel-gradient loss, depth capped
at 80 m as is usual for KITTI.
"""

from transpose_jax.config import default_config


def get_config():
    c = default_config()
    c.depth.update(backbone_depth=101, max_depth=80.0)
    c.data.update(
        dataset="kitti", root="data/kitti", splits=("train", "val", "val"),
        image_size=(352, 1216), batch_size=8, max_objects=1,
    )  # fmt: skip
    c.optimizer.update(lr=1e-4, schedule="cosine", backbone_lr_mult=0.1, warmup_steps=500)
    c.train.update(stage="depth", steps=50000, checkpoint_every=2000, eval_every=2000)
    c.eval.update(depth_crop="garg")  # Table I over Garg et al.'s crop, as monodepth reports it
    return c
