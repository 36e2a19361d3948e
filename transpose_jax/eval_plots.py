"""The evaluation's figures (PNG, matplotlib Agg): accuracy–threshold curves per class, translation
and quaternion traces of sampled frames (TransPose Figs. 9–18), a grid of pose overlays, and
RGB | GT depth | predicted depth rows (Fig. 4)."""

from __future__ import annotations

import pathlib
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from transpose_jax import geometry
from transpose_jax.data.resize import IMAGENET_MEAN, IMAGENET_STD
from transpose_jax.overlay import colour_depth, draw_overlay


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_plots(
    out_dir: pathlib.Path,
    results: Mapping[str, Any],
    rows: Mapping[str, np.ndarray],
    models: Mapping[str, Any],
    samples: Sequence[Mapping[str, Any]],
) -> list[pathlib.Path]:
    """Write every figure under ``out_dir`` and return their paths."""
    written = []
    if len(rows["label"]):
        written.append(accuracy_curves(out_dir / "accuracy_curves.png", results, rows, models))
        written += pose_traces(out_dir / "traces", rows, models)
    if samples and "labels" in samples[0]:
        written.append(overlay_grid(out_dir / "overlays.png", samples, models))
    if samples and samples[0]["pred_depth"] is not None:
        written.append(depth_rows(out_dir / "depth.png", samples))
    return written


def accuracy_curves(
    path: pathlib.Path,
    results: Mapping[str, Any],
    rows: Mapping[str, np.ndarray],
    models: Mapping[str, Any],
    max_threshold: float = 0.1,
) -> pathlib.Path:
    """Accuracy (%) against the ADD / ADD-S threshold (0–10 cm), per class, t2 dashed, t solid."""
    plt = _pyplot()
    names = list(models["names"])
    labels = rows["label"].astype(int)
    thr = np.linspace(0, max_threshold, 101)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    colours = class_colours(len(names))
    for ax, metric, title in ((axes[0], "add", "ADD"), (axes[1], "add_s", "ADD-S")):
        for c in np.unique(labels):
            colour = colours[c]
            for key, style in (("refined", "-"), ("unrefined", "--")):
                e = results[key]["errors"][metric][labels == c]
                acc = (e[None, :] < thr[:, None]).mean(1) * 100
                ax.plot(
                    thr * 100,
                    acc,
                    style,
                    color=colour,
                    label=f"{names[c]}" if key == "refined" else None,
                )
        ax.set(
            title=f"{title} (solid: refined t, dashed: t2)",
            xlabel="threshold (cm)",
            ylim=(0, 100),
            xlim=(0, max_threshold * 100),
        )
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("accuracy (%)")
    # beside the axes, in columns of 12: 21 YCB-Video classes ran off a legend inside them
    handles, texts = axes[0].get_legend_handles_labels()
    fig.legend(handles, texts, fontsize=8, loc="center left", bbox_to_anchor=(1.0, 0.5),
               ncol=max(1, -(-len(texts) // 12)))  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def aligned_quaternions(R_gt: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quaternions (w, x, y, z) of ``R_gt`` and ``R`` (``[N, 3, 3]``) for plotting side by side:
    q and −q are one rotation, so the prediction's sign is the one nearest the ground truth's
    (``geometry.matrix_to_quaternion`` fixes w ≥ 0 for each alone, which near 180°, w ≈ 0, puts
    two close rotations on opposite sides of zero)."""
    q_gt = np.asarray(geometry.matrix_to_quaternion(R_gt))
    q_pr = np.asarray(geometry.matrix_to_quaternion(R))
    return q_gt, q_pr * np.where((q_gt * q_pr).sum(-1, keepdims=True) < 0, -1.0, 1.0)


def class_colours(n: int) -> np.ndarray:
    """``[n, 4]`` RGBA, one distinct colour per class: matplotlib's tab10, tab20, or beyond 20
    classes evenly spread turbo hues (``f"C{c % 10}"`` gave YCB-Video's 21 classes 10 colours)."""
    from matplotlib import colormaps

    if n > 20:
        return colormaps["turbo"](np.linspace(0, 1, n))
    return colormaps["tab10" if n <= 10 else "tab20"](np.arange(n))


def pose_traces(
    folder: pathlib.Path, rows: Mapping[str, np.ndarray], models: Mapping[str, Any], num: int = 20
) -> list[pathlib.Path]:
    """Per class: tx, ty, tz and qx, qy, qz, qw of up to ``num`` objects, GT vs prediction."""
    plt = _pyplot()
    folder.mkdir(parents=True, exist_ok=True)
    names = list(models["names"])
    labels = rows["label"].astype(int)
    out = []
    for c in np.unique(labels):
        idx = np.nonzero((labels == c) & rows["hit"].astype(bool))[0]
        if idx.size == 0:
            continue
        idx = idx[np.linspace(0, idx.size - 1, min(num, idx.size)).astype(int)]
        q_gt, q_pr = aligned_quaternions(rows["R_gt"][idx], rows["R"][idx])
        fig, axes = plt.subplots(2, 4, figsize=(14, 5.5))
        x = np.arange(idx.size)
        for j, comp in enumerate("xyz"):
            ax = axes[0, j]
            ax.plot(x, rows["t_gt"][idx, j], "o-")
            ax.plot(x, rows["t"][idx, j], "s--")
            ax.plot(x, rows["t2"][idx, j], "^:", alpha=0.6)
            ax.set(title=f"t{comp} (m)", xlabel="frame")
        axes[0, 3].axis("off")
        for j, comp in enumerate(("x", "y", "z", "w")):
            k = (j + 1) % 4  # quaternions are (w, x, y, z)
            ax = axes[1, j]
            ax.plot(x, q_gt[:, k], "o-")
            ax.plot(x, q_pr[:, k], "s--")
            ax.set(title=f"q{comp}", xlabel="frame", ylim=(-1.05, 1.05))
        # one legend in the empty panel, over no data (and no search for a free corner); the
        # rows share their styles
        entries = ("ground truth", "prediction: refined t, q", "regressed t2")
        axes[0, 3].legend(axes[0, 0].get_lines(), entries, loc="center")
        fig.suptitle(f"{names[c]}: {idx.size} sampled objects")
        # fixed margins: tight_layout measured every label of the 8 axes, 40 % of the figure's
        # time (one figure per class, 21 for YCB-Video)
        fig.subplots_adjust(left=0.05, right=0.99, bottom=0.09, top=0.89, wspace=0.28, hspace=0.45)
        # a class name is the user's ("apple/red", "..."): one file name of safe characters
        safe = re.sub(r"[^\w.-]+", "_", names[c]).strip(".") or f"class_{c}"
        if (folder / f"{safe}.png") in out:  # "apple/red" and "apple_red": both kept
            safe = f"{safe}_{c}"
        path = folder / f"{safe}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        out.append(path)
    return out


def _rgb(sample: Mapping[str, Any]) -> np.ndarray:
    img = (np.asarray(sample["image"]) * IMAGENET_STD + IMAGENET_MEAN) * 255
    return np.clip(img, 0, 255).astype(np.uint8)


def overlay_grid(
    path: pathlib.Path,
    samples: Sequence[Mapping[str, Any]],
    models: Mapping[str, Any],
    *,
    cols: int = 4,
) -> pathlib.Path:
    """A grid of the sampled frames with the 3D box and axes of the detection that the protocol
    scores for each ground-truth object: ``sample["picked"]``, the query
    :func:`evaluate.pick_detections` gave each one (every instance of a class its own; none for a
    miss, e.g. a query below ``eval.score_threshold``)."""
    import cv2

    points = np.asarray(models["points"])
    info = dict(bbox_min=points.min(1).tolist(), bbox_max=points.max(1).tolist())
    tiles = []
    for s in samples[: cols * 3]:
        dets = []
        for q in np.unique(np.asarray(s["picked"])):
            if q < 0:  # a miss
                continue
            c = int(s["labels"][q])
            dets.append(
                dict(
                    label=c,
                    score=float(s["scores"][q]),
                    box=s["boxes"][q],
                    R=s["R"][q],
                    t=s["t"][q],
                    **{"class": models["names"][c]},
                )
            )
        tiles.append(draw_overlay(_rgb(s), dets, np.asarray(s["K"], np.float64), info))
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    grid = np.concatenate(
        [np.concatenate(tiles[i : i + cols], 1) for i in range(0, len(tiles), cols)], 0
    )
    scale = max(1, int(np.ceil(640 / grid.shape[1])))
    grid = cv2.resize(grid, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(path), grid[..., ::-1])
    return path


def depth_rows(
    path: pathlib.Path, samples: Sequence[Mapping[str, Any]], rows: int = 4
) -> pathlib.Path:
    """RGB | ground-truth depth | predicted depth for the first sampled frames (Fig. 4)."""
    plt = _pyplot()
    samples = samples[:rows]
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    fig, axes = plt.subplots(len(samples), 3, figsize=(9, 2.4 * len(samples)), squeeze=False)
    for r, s in enumerate(samples):
        gt, pred = np.asarray(s["gt_depth"]), np.asarray(s["pred_depth"])
        # one scale for both maps: the ground truth's farthest depth, else the prediction's
        source = gt if (gt > 0).any() else pred
        top = float(source[source > 0].max()) if (source > 0).any() else 1.0
        for ax, img, title in (
            (axes[r, 0], _rgb(s), "RGB"),
            (axes[r, 1], colour_depth(gt, top), "GT depth (white: none)"),
            (axes[r, 2], colour_depth(pred, top), "predicted depth"),
        ):
            ax.imshow(img)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
        scale = ScalarMappable(Normalize(0.0, top), "turbo")
        fig.colorbar(scale, ax=list(axes[r, 1:]), fraction=0.03, pad=0.02, label="depth (m)")
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path
