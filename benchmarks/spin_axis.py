"""What part of a rotation error is the spin about the object's own axis: each class's errors split
into the axis's direction (swing) and the turn about the axis (twist), and the ADD AUC with
either one undone.

A round fruit whose marks sit at the two ends of an axis (the orange's stem scar and navel, the
lemon's tips, the apple's stem and calyx) shows where that axis points through two small spots,
and its spin about the axis only through one tinted side. With ``R̂ = R·E`` and the swing-twist
decomposition ``E = S·T`` about the class axis ``a`` (model frame; ``T`` a turn about ``a``, ``S``
a turn about an axis perpendicular to it), the swing angle is the angle between ``R·a`` and
``R̂·a`` and the twist is ``T``'s angle. ``R̂·T⁻¹ = R·S`` is the estimate with its spin put right
(the ADD an estimator would have that knew the spin), ``R·T`` the one with its axis put right.
The script also finds the axis the errors turn about most (:func:`error_axis`) and puts that
turn right. Translations stay as predicted; predictions pair with ground truth as in
``half_turns.py``.

Each class's axis: the line through its first two spot marks (``data.meshes.FRUIT_MARKS``), else
its declared continuous symmetry axis (``models_info.json``), else the longest principal axis of
its model points.

    python benchmarks/spin_axis.py --root data/fruit_long_cues \
        --bop-results runs/long_32k_d32k/eval_test/bop_results.csv [--split test]
"""

from __future__ import annotations

import argparse
import json
import pathlib
from collections.abc import Mapping, Sequence

import numpy as np
from common import pair_with_ground_truth, read_bop_results
from scipy.spatial.transform import Rotation

from transpose_jax import metrics
from transpose_jax.data.bop import BOPDataset
from transpose_jax.data.meshes import FRUIT_MARKS, Spot
from transpose_jax.data.pipeline import model_arrays

NUM_POINTS = 1000


def swing_twist(E: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Swing-twist decomposition ``E = S·T`` of ``[N, 3, 3]`` rotations about a unit ``axis``
    ``[3]``: ``T`` turns about ``axis``, ``S`` about an axis perpendicular to it.

    Returns:
      ``(S, T)``, each ``[N, 3, 3]``. Where the twist is undefined (a half-turn swing, the
      quaternion's ``w`` and its part along ``axis`` both 0) ``T`` is the identity.
    """
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    q = Rotation.from_matrix(E).as_quat()  # x, y, z, w
    along = q[:, :3] @ a
    qt = np.concatenate([along[:, None] * a, q[:, 3:]], axis=1)
    norm = np.linalg.norm(qt, axis=1, keepdims=True)
    qt = np.where(norm > 1e-9, qt / np.maximum(norm, 1e-12), [0.0, 0.0, 0.0, 1.0])
    T = Rotation.from_quat(qt).as_matrix()
    return E @ np.swapaxes(T, -1, -2), T


def spin_errors(
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    R_pred: np.ndarray,
    t_pred: np.ndarray,
    points: np.ndarray,
    axis: np.ndarray,
) -> dict[str, float]:
    """Median rotation / swing / twist errors (degrees) of N predictions of one class, and their
    ADD AUC (%) as measured (``measured``), with the spin put right (``spin_right``: ``R·S``) and
    with the axis put right (``axis_right``: ``R·T``); and the axis the errors turn about most
    (``error_axis`` ``[3]``, model frame, and ``error_axis_share``, :func:`error_axis`) with the
    ADD AUC where the turn about it is put right (``error_axis_right``).

    Args:
      R_gt, R_pred: ``[N, 3, 3]``; t_gt, t_pred: ``[N, 3]`` (m); points: ``[P, 3]`` (m);
      axis: ``[3]``, model frame.
    """
    E = np.swapaxes(R_gt, -1, -2) @ R_pred
    S, T = swing_twist(E, axis)
    u, share = error_axis(E)
    S_u, _ = swing_twist(E, u)

    def auc(R: np.ndarray) -> float:
        return metrics.pose_auc(np.asarray(metrics.add(R_gt, t_gt, R, t_pred, points), np.float64))

    eye = np.broadcast_to(np.eye(3), E.shape)
    return {
        "rotation": float(np.median(np.asarray(metrics.rotation_error(eye, E)))),
        "swing": float(np.median(np.asarray(metrics.rotation_error(eye, S)))),
        "twist": float(np.median(np.asarray(metrics.rotation_error(eye, T)))),
        "measured": auc(R_pred),
        "spin_right": auc(R_gt @ S),
        "axis_right": auc(R_gt @ T),
        "error_axis": u,
        "error_axis_share": share,
        "error_axis_right": auc(R_gt @ S_u),
    }


def error_axis(E: np.ndarray) -> tuple[np.ndarray, float]:
    """The model-frame axis the errors ``E`` ``[N, 3, 3]`` turn about most: the leading
    eigenvector of ``Σ θ²·u·uᵀ`` over their rotation vectors ``θ·u``, and the share of ``Σ θ²``
    it carries (1/3 for errors about every axis alike, 1 for errors about that axis alone)."""
    v = Rotation.from_matrix(E).as_rotvec()
    values, vectors = np.linalg.eigh(v.T @ v)
    return vectors[:, -1], float(values[-1] / max(values.sum(), 1e-12))


def class_axis(name: str, info: Mapping, points: np.ndarray) -> tuple[np.ndarray, str]:
    """A class's axis (unit ``[3]``, model frame) and where it came from (see the module
    docstring): ``"marks"``, ``"symmetry"`` or ``"principal"``."""
    spots = [m for m in FRUIT_MARKS.get(name, ()) if isinstance(m, Spot)]
    if len(spots) >= 2:
        d = np.subtract(spots[0].centre, spots[1].centre)
        return d / np.linalg.norm(d), "marks"
    continuous = info.get("symmetries_continuous", [])
    if continuous:
        d = np.asarray(continuous[0]["axis"], np.float64)
        return d / np.linalg.norm(d), "symmetry"
    centred = points - points.mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)
    return vectors[:, -1], "principal"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", required=True, type=pathlib.Path, help="BOP-layout dataset root")
    p.add_argument("--bop-results", required=True, type=pathlib.Path,
                   help="an evaluation's bop_results.csv (bin/evaluate)")  # fmt: skip
    p.add_argument("--split", default="test", help="the split the evaluation ran on")
    args = p.parse_args(argv)
    if not args.bop_results.is_file():
        p.error(f"--bop-results {args.bop_results}: no such file")
    if not (args.root / args.split).is_dir():
        p.error(f"--root {args.root}: no {args.split}/ split folder")
    dataset = BOPDataset(args.root, args.split)
    infos = json.loads((args.root / "models" / "models_info.json").read_text())
    points = model_arrays(dataset.models, NUM_POINTS, 0)["points"]
    paired = pair_with_ground_truth(read_bop_results(args.bop_results), args.root / args.split)
    head = ["class", "axis", "objects", "median rotation error", "median swing (axis direction)"]
    head += ["median twist (spin)", "ADD AUC measured", "spin put right", "axis put right"]
    head += ["errors turn most about", "share of Σθ²", "that turn put right"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for c, obj_id in enumerate(dataset.obj_ids):
        if obj_id not in paired:
            continue
        name = dataset.models["names"][c]
        axis, source = class_axis(name, infos[str(obj_id)], np.asarray(points[c], np.float64))
        r = spin_errors(**paired[obj_id], points=points[c], axis=axis)
        row = [name, f"{source} ({' '.join(f'{v:+.2f}' for v in axis)})"]
        row += [str(len(paired[obj_id]["R_gt"]))]
        row += [f"{r[k]:.1f}°" for k in ("rotation", "swing", "twist")]
        row += [f"{r[k]:.1f}" for k in ("measured", "spin_right", "axis_right")]
        row += [" ".join(f"{v:+.2f}" for v in r["error_axis"]), f"{r['error_axis_share']:.2f}"]
        row += [f"{r['error_axis_right']:.1f}"]
        print("| " + " | ".join(row) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
