"""Can the rotation be learned from the image? A small CNN regressing it from ground-truth crops.

A diagnostic for a dataset, not a part of the estimator: the detector's rotation head has to learn
the same map with far more besides (finding and classifying the object, its box, its
translation), so a rotation this probe cannot learn the detector will not either. Every object
of a BOP-layout split at least ``--min-visib`` visible is cropped to a square around its full
box (``bbox_obj``), side 1.2 × its longer edge, resized to ``--size`` pixels (the object centred
and at one scale: nothing left to learn but the rotation). The probe — four stages of two 3×3
convolutions with ReLU (the first stage max-pooled, the others strided), a 256-wide dense layer
and a 6D rotation (Zhou et al. 2019) per class — is trained with AdamW on one of

- ``shape_match``: the detector's L_R (TransPose eq. 7, PoseCNN's ShapeMatch; m), or
- ``matrix``: ``‖R̂ − R‖_F²``, the squared Frobenius distance of the rotation matrices,

and prints, at five points of the schedule, the training loss and each class's mean geodesic
rotation error on the validation crops (a rotation independent of the image scores 126.5° on
uniformly random rotations; symmetric classes are measured without their symmetry).

    python benchmarks/rotation_probe.py --root data/fruit_synthetic [--loss shape_match]
        [--size 48] [--steps 1000] [--batch 64] [--lr 1e-3] [--json FILE]
"""

from __future__ import annotations

import argparse
import pathlib
import time

import cv2
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from transpose_jax import geometry, losses, metrics
from transpose_jax.data.bop import BOPDataset
from transpose_jax.data.io import DatasetError
from transpose_jax.data.pipeline import model_arrays
from transpose_jax.eval_outputs import strict_json

LOSSES = ("shape_match", "matrix")
NUM_POINTS = 200


def crops(
    root: str | pathlib.Path, split: str, size: int, min_visib: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, BOPDataset]:
    """Square ground-truth crops of a split.

    Returns:
      (images uint8 [N, size, size, 3], labels int [N], R float32 [N, 3, 3], the dataset).
    """
    ds = BOPDataset(root, split, box="full", min_visib_fract=min_visib)
    images, labels, rotations = [], [], []
    for i in range(len(ds)):
        rec = ds[i]
        for box, label, R in zip(rec["boxes"], rec["labels"], rec["R"], strict=True):
            (x0, y0, x1, y1), half = box, 0.6 * max(box[2] - box[0], box[3] - box[1])
            cx, cy, scale = 0.5 * (x0 + x1), 0.5 * (y0 + y1), size / (2.0 * half)
            M = np.array([[scale, 0, size / 2 - scale * cx], [0, scale, size / 2 - scale * cy]])
            images.append(cv2.warpAffine(rec["image"], M, (size, size), flags=cv2.INTER_AREA))
            labels.append(int(label))
            rotations.append(R)
    if not images:
        raise SystemExit(f"{root}/{split}: no object at least {min_visib} visible")
    return np.stack(images), np.asarray(labels), np.asarray(rotations, np.float32), ds


class Probe(nn.Module):
    """Crops ``[B, S, S, 3]`` in [0, 1] and class ids ``[B]`` -> rotations ``[B, 3, 3]``."""

    num_classes: int
    width: int = 32

    @nn.compact
    def __call__(self, x: jax.Array, labels: jax.Array) -> jax.Array:
        for stage, channels in enumerate(
            (self.width, 2 * self.width, 4 * self.width, 4 * self.width)
        ):
            x = nn.relu(nn.Conv(channels, (3, 3), strides=1 if stage == 0 else 2)(x))
            x = nn.relu(nn.Conv(channels, (3, 3))(x))
            if stage == 0:
                x = nn.max_pool(x, (2, 2), (2, 2))
        x = nn.relu(nn.Dense(256)(x.reshape(x.shape[0], -1)))
        identity = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]), self.num_classes)
        out = nn.Dense(6 * self.num_classes, bias_init=lambda *_: identity)(x)
        out = out.reshape(x.shape[0], self.num_classes, 6)
        return geometry.rot6d_to_matrix(jnp.take_along_axis(out, labels[:, None, None], 1)[:, 0])


def probe(
    root: str | pathlib.Path,
    *,
    loss: str = "shape_match",
    size: int = 48,
    steps: int = 1000,
    batch: int = 64,
    lr: float = 1e-3,
    min_visib: float = 0.3,
    seed: int = 0,
    splits: tuple[str, str] = ("train", "val"),
) -> dict:
    """Train the probe and measure it (see the module docstring).

    Returns:
      dict(classes [C], crops {train, val}, rows [{step, train_loss, val_rot_deg [C]}]).
    Raises:
      ValueError: ``loss`` not one of :data:`LOSSES`, ``size`` < 2 (the first stage's 2×2 max
        pool), ``steps`` < 0, ``batch`` < 1, ``lr`` not > 0 or ``min_visib`` outside [0, 1].
    """
    if loss not in LOSSES:
        raise ValueError(f"loss: {loss!r} is not one of {LOSSES}")
    for name, value, ok, need in (
        ("size", size, size >= 2, ">= 2"), ("steps", steps, steps >= 0, ">= 0"),
        ("batch", batch, batch >= 1, ">= 1"), ("lr", lr, lr > 0, "> 0"),
        ("min_visib", min_visib, 0 <= min_visib <= 1, "in [0, 1]"),
    ):  # fmt: skip
        if not ok:
            raise ValueError(f"{name}: must be {need}, got {value}")
    x_tr, y_tr, R_tr, ds = crops(root, splits[0], size, min_visib)
    x_va, y_va, R_va, _ = crops(root, splits[1], size, min_visib)
    arrays = model_arrays(ds.models, NUM_POINTS, seed)
    points, symmetric = jnp.asarray(arrays["points"]), jnp.asarray(arrays["symmetric"])
    model = Probe(len(ds.class_names))
    params = model.init(jax.random.key(seed), jnp.zeros((1, size, size, 3)), jnp.zeros(1, int))
    optimizer = optax.adamw(lr, weight_decay=1e-4)
    opt_state = optimizer.init(params)

    def objective(params, x, y, R):
        R_pred = model.apply(params, x, y)
        if loss == "matrix":
            return jnp.mean(jnp.sum((R_pred - R) ** 2, axis=(-2, -1)))
        return jnp.mean(losses.shape_match(R, R_pred, points[y], symmetric[y]))

    @jax.jit
    def step(params, opt_state, x, y, R):
        value, grads = jax.value_and_grad(objective)(params, x.astype(jnp.float32) / 255.0, y, R)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    predict = jax.jit(lambda params, x, y: model.apply(params, x.astype(jnp.float32) / 255.0, y))

    def val_errors(params) -> list[float]:
        R_pred = np.concatenate(
            [
                predict(params, x_va[i : i + 256], y_va[i : i + 256])
                for i in range(0, len(y_va), 256)
            ]
        )
        err = np.asarray(metrics.rotation_error(R_va, R_pred))
        return [
            float(err[y_va == c].mean()) if (y_va == c).any() else float("nan")
            for c in range(len(ds.class_names))
        ]

    rng = np.random.default_rng(seed)
    marks = sorted({0, steps // 4, steps // 2, 3 * steps // 4, steps})
    rows, recent = [], []
    start = time.perf_counter()
    for k in range(steps + 1):
        if k in marks:
            train_loss = float(np.mean(recent)) if recent else float("nan")
            rows.append(dict(step=k, train_loss=train_loss, val_rot_deg=val_errors(params)))
            recent = []
        if k == steps:
            break
        idx = rng.integers(len(y_tr), size=batch)
        params, opt_state, value = step(params, opt_state, x_tr[idx], y_tr[idx], R_tr[idx])
        recent.append(float(value))
    return dict(
        classes=ds.class_names,
        crops=dict(train=len(y_tr), val=len(y_va)),
        loss=loss,
        size=size,
        seconds=time.perf_counter() - start,
        rows=rows,
    )


def table(result: dict) -> str:
    """Markdown table of :func:`probe`'s rows."""
    names = result["classes"]
    lines = [
        f"rotation probe: {result['loss']} loss, {result['size']} px crops, "
        f"{result['crops']['train']} train / {result['crops']['val']} val, "
        f"{result['seconds']:.0f} s",
        "| step | train loss | " + " | ".join(f"{n} val rot°" for n in names) + " |",
        "|---" * (2 + len(names)) + "|",
    ]
    for row in result["rows"]:
        errors = " | ".join(f"{e:.1f}" for e in row["val_rot_deg"])
        lines.append(f"| {row['step']} | {row['train_loss']:.4f} | {errors} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", required=True, help="BOP-layout dataset (train and val splits)")
    parser.add_argument("--loss", choices=LOSSES, default="shape_match")
    parser.add_argument("--size", type=int, default=48, help="crop side in pixels")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--min-visib", type=float, default=0.3, help="least visible fraction")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", metavar="FILE", help="also write the result as JSON")
    args = parser.parse_args(argv)
    try:
        result = probe(
            args.root,
            loss=args.loss,
            size=args.size,
            steps=args.steps,
            batch=args.batch,
            lr=args.lr,
            min_visib=args.min_visib,
            seed=args.seed,
        )
    except DatasetError as e:  # names the file under --root that is missing or malformed
        parser.error(f"--root: {e}")
    except ValueError as e:  # "batch: must be >= 1, got 0" -> "--batch: must be >= 1, got 0"
        name, _, message = str(e).partition(":")
        parser.error(f"--{name.replace('_', '-')}:{message}")
    print(table(result))
    if args.json:
        # a class without validation crops has NaN errors: null in strict JSON
        pathlib.Path(args.json).write_text(strict_json(result) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
