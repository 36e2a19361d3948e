"""bin/train --config configs/kitti_depth.py --workdir runs/kitti_depth --config.data.root=/path/to/kitti  (a GPU job)

The Depth Estimation Network alone on KITTI (the paper's Table I): the official depth layout
(``data_depth_annotated.zip`` unpacked in ``<root>`` or in ``<root>/data_depth_annotated``:
``[data_depth_annotated/]train|val/<drive>/proj_depth/groundtruth/image_02/*.png`` beside the raw
``<root>/<date>/<drive>/`` images; elsewhere: ``--config.data.depth_root``) with the Eigen split
lists ``<root>/train.txt`` and ``<root>/val.txt`` (or ``data.split_files``), a ResNet-101 FPN with
CARAFE upsampling, L1 + Sobel-gradient loss, depth capped at 80 m as is usual for KITTI.

An object-benchmark folder (``…/object/training``: ``image_2/``, ``velodyne/``, ``calib/``) is read
with its projected Velodyne scans; each split then needs its frame-id list at ``<root>/train.txt``,
``<root>/val.txt`` (or ``data.split_files``), or ``--config.data.split_files.val=all`` to read a
split whole (every frame: a split read so beside another is not held out from it).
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
