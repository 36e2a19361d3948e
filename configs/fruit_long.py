"""bin/train --config configs/fruit_long.py --workdir runs/fruit_long  (about 2 h on 2 CPU cores)

The demo's synthetic fruit and model (``fruit_synthetic.py``: 120x160, ResNet-18 at half width
with a dilated last stage, a 2 + 2 layer pre-norm transformer, queries selected from the encoder's
proposals, pose weight 1) with 6,000 training images (rendered into ``data/fruit_long_cues``) and
a longer schedule: 32,000 steps of batch 8 (43 epochs), warmup and cosine decay. Two changes make
the rotation of the round fruit learnable here: the fruit wear their natural marks (stem, calyx
or navel, tips, a tinted side: ``data.cues="natural"``), and the rotation head also reads
RoIAligned stride-4 (C2) features of its box (``model.rotation_input="roi"``,
``model.roi_level="C2"``; the paper's head reads the query alone, ``"query"``, the package
default). Aimed at the paper's fruit numbers (Table III: ADD 85.30, ADD-S 90.79); measured
(BENCHMARKS.md, 2026-12-24, 2 h 3 min on a Zen 5 with reviews and tests beside it): test ADD
AUC 68.0, ADD-S 92.9 (16,000 steps: 60.3, 92.3 in 54 min; 9,000 steps: 56.5, there 51.2 reading
C3 and 47.5 with neither change). The detector alone resumed to 64,000 steps
(``--config.train.stage=detector``) and joined with a 32,000-step depth run by
``--config.train.steps=0`` (README): ADD 71.3, ADD-S 92.3. (All with eq. 14's fusion; the config now inherits the demo's
``refine.fusion="depth"``: +0.20 ADD, +0.22 ADD-S on a 9,000-step detector, BENCHMARKS.md.)
Converted DETR weights (``--config.train.init_detector=DIR``, README
"Convert PyTorch weights") need DETR's own query and norm settings:
``--config.model.query_selection=learned --config.model.pre_norm=False``.
"""

import pathlib

from transpose_jax.config import load_config


def get_config():
    c = load_config(pathlib.Path(__file__).with_name("fruit_synthetic.py"))
    c.data.update(root="data/fruit_long_cues", num_images=(6000, 200, 400), cues="natural")
    # The rotation FFN also reads its box's RoIAligned C2 features: with the marks, the round
    # fruit's rotation then learns (test apple 64°, orange 95° against 129° and 124° without;
    # 97° and 111° reading C3, stride 8, where a median box of 44 px spans 5.5 cells, not 11).
    c.model.update(rotation_input="roi", roi_level="C2")
    # The depth network at half width. (The demo moved to a quarter-width depth network to fit
    # more detector steps in its 20 minutes; over a whole schedule the wider one is more accurate:
    # demo test abs_rel 0.06 at half width after 2,000 steps, 0.07 at quarter width after 3,000.)
    c.depth.update(backbone_width=32, fpn_dim=64, compressed_channels=32)
    c.optimizer.update(warmup_steps=300)
    # One 32,000-step cosine: test ADD 68.0 against 60.3 after 16,000 steps and 56.5 after 9,000
    # (the rotation still learning: validation ShapeMatch 0.0296 m at the end of 16,000 steps,
    # 0.0256 m at step 16,000 and 0.0215 m at 24,000 of this schedule).
    c.train.update(steps=32000, eval_every=8000, checkpoint_every=500)
    return c
