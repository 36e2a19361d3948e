"""The tiny training setup that test_train and test_pretrained share.

``configs/tiny.py`` with a constant learning rate (:data:`OVERRIDES`), an in-memory dataset of
coloured boxes with poses and depth (:class:`BoxesDataset`), and run folders written as
``bin/train`` leaves them (:func:`saved_run`, :func:`stage_run`).
"""

from __future__ import annotations

import pathlib

import jax
import numpy as np

from transpose_jax import train as train_lib
from transpose_jax.checkpoint import Checkpointer
from transpose_jax.config import load_config

REPO = pathlib.Path(__file__).resolve().parents[1]
OVERRIDES = (
    "optimizer.schedule=constant",
    "train.steps=20",
    "train.checkpoint_every=5",
    "train.log_every=5",
    "train.eval_every=10",
    "train.eval_batches=2",
    "train.plot_every=10",
)


class BoxesDataset:
    """``n`` 64×64 images with 1–3 coloured rectangles, poses and depth; seeded per record."""

    num_classes = 5

    def __init__(self, n: int = 8, seed: int = 0):
        self.n, self.seed = n, seed
        rng = np.random.default_rng(123)
        self.models = dict(
            names=[f"class{i}" for i in range(self.num_classes)],
            points=(rng.normal(size=(self.num_classes, 64, 3)) * 0.03).astype(np.float32),
            symmetric=np.arange(self.num_classes) % 2 == 0,
            diameter=np.full(self.num_classes, 0.12, np.float32),
        )
        self.class_names = self.models["names"]

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng([self.seed, i])
        n = int(rng.integers(1, 4))
        image = np.full((64, 64, 3), 40, np.uint8)
        labels = rng.integers(0, self.num_classes, n)
        boxes, masks = [], np.zeros((n, 64, 64), bool)
        for j in range(n):
            x1, y1 = rng.integers(0, 44, 2)
            w, h = rng.integers(10, 20, 2)
            image[y1 : y1 + h, x1 : x1 + w] = (60 + 40 * labels[j], 200 - 30 * labels[j], 120)
            masks[:, y1 : y1 + h, x1 : x1 + w] = False  # the later rectangle covers the earlier
            masks[j, y1 : y1 + h, x1 : x1 + w] = True
            boxes.append([x1, y1, x1 + w - 1, y1 + h - 1])
        q = rng.normal(size=(n, 4))
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        w_, x, y, z = q.T
        R = np.stack([
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w_ * z), 2 * (x * z + w_ * y)], -1),
            np.stack([2 * (x * y + w_ * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w_ * x)], -1),
            np.stack([2 * (x * z - w_ * y), 2 * (y * z + w_ * x), 1 - 2 * (x * x + y * y)], -1),
        ], 1)  # fmt: skip
        t = np.stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n),
                      rng.uniform(0.5, 1.0, n)], -1)  # fmt: skip
        depth = np.where(rng.random((64, 64)) < 0.8, rng.uniform(0.5, 2.0, (64, 64)), 0.0)
        return dict(
            id=f"boxes/{i:06d}",
            image=image,
            depth=depth.astype(np.float32),
            K=np.array([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]]),
            labels=labels,
            R=R,
            t=t,
            boxes=np.asarray(boxes, np.float64),
            masks=masks,
            visib_fract=np.ones(n),
        )


def boxes_data(train=None, val=None) -> dict:
    return {"train": train or BoxesDataset(), "val": val or BoxesDataset(n=4, seed=1)}


def saved_run(workdir: pathlib.Path, config, state, names=None) -> pathlib.Path:
    """A run folder as bin/train leaves it: ``config.json``, ``models.json`` (the class names of
    BoxesDataset, or ``names``) and one checkpoint of ``state``."""
    from transpose_jax import run_files

    workdir.mkdir(parents=True)
    (workdir / "config.json").write_text(config.to_json_best_effort())
    models = BoxesDataset().models
    run_files.save_model_info(workdir, {**models, "names": names or models["names"]})
    ck = Checkpointer(workdir / "checkpoints", keep=1, async_save=False)
    ck.save(int(state.step), state, {"step": int(state.step)})
    ck.close()
    return workdir


def stage_run(workdir: pathlib.Path, stage: str, shift: float, names=None):
    """A ``stage`` run whose parameters are a fresh init shifted by ``shift`` (batch stats by
    ``|shift|``), at step 40: ``(folder, host state)``."""
    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, f"train.stage={stage}"))
    task = train_lib.build_task(config)
    fresh = jax.device_get(train_lib.init_state(task, train_lib.make_mesh()))
    state = fresh.replace(
        params=jax.tree.map(lambda x: x + shift, fresh.params),
        batch_stats=jax.tree.map(lambda x: x + abs(shift), fresh.batch_stats),
        step=np.int32(40),
    )
    return saved_run(workdir, config, state, names), state
