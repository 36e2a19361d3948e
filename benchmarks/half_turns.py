"""What a half-turn ambiguity costs: an evaluation's ADD AUC per class as measured, and with the
half turn about each model axis undone wherever the rotation error exceeds 150°.

An object that looks the same turned by 180° about one of its axes (a curved banana lying on its
side, end over end) gets rotations either right or off by that half turn, ``R̂ = R·H`` with
``H = diag(1, −1, −1)`` for the x axis (and its likes for y and z). The evaluation's pose-error
table shows it as a split of the errors between below 30° and above 150°; this script says about
which axis the turn is (the axis whose undoing, ``R̂·H``, helps) and how much ADD it costs. The
translations stay as predicted; each prediction is paired with the ground truth of its class in
its image nearest in translation (the evaluation's own pairing, for one instance per class).

    python benchmarks/half_turns.py --root data/fruit_long_cues \
        --bop-results runs/fruit_long/eval_test/bop_results.csv [--split test]
"""

from __future__ import annotations

import argparse
import pathlib
from collections.abc import Sequence

import numpy as np
from common import pair_with_ground_truth, read_bop_results

from transpose_jax import metrics
from transpose_jax.data.bop import BOPDataset
from transpose_jax.data.pipeline import model_arrays

NUM_POINTS = 1000
#: ``H`` of the half turn about the model's x, y and z axes.
HALF_TURNS = {
    "x": np.diag([1.0, -1.0, -1.0]),
    "y": np.diag([-1.0, 1.0, -1.0]),
    "z": np.diag([-1.0, -1.0, 1.0]),
}


def undone_half_turns(
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    R_pred: np.ndarray,
    t_pred: np.ndarray,
    points: np.ndarray,
    threshold_deg: float = 150.0,
) -> dict[str, float]:
    """ADD AUC (%) of N predictions of one class as they are (``measured``) and with ``R̂·H`` for
    each axis of :data:`HALF_TURNS` where the rotation error exceeds ``threshold_deg``
    (``undone_<axis>``), and ``turned_over``: the share (%) of those predictions.

    Args:
      R_gt, R_pred: ``[N, 3, 3]``; t_gt, t_pred: ``[N, 3]`` (m); points: ``[P, 3]`` (m).
    """
    turned = np.asarray(metrics.rotation_error(R_gt, R_pred)) > threshold_deg

    def auc(R: np.ndarray) -> float:
        return metrics.pose_auc(np.asarray(metrics.add(R_gt, t_gt, R, t_pred, points), np.float64))

    out = {"measured": auc(R_pred), "turned_over": float(turned.mean() * 100)}
    for axis, H in HALF_TURNS.items():
        out[f"undone_{axis}"] = auc(np.where(turned[:, None, None], R_pred @ H, R_pred))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", required=True, type=pathlib.Path, help="BOP-layout dataset root")
    p.add_argument("--bop-results", required=True, type=pathlib.Path,
                   help="an evaluation's bop_results.csv (bin/evaluate)")  # fmt: skip
    p.add_argument("--split", default="test", help="the split the evaluation ran on")
    p.add_argument("--threshold", type=float, default=150.0, help="degrees")
    args = p.parse_args(argv)
    if not args.bop_results.is_file():
        p.error(f"--bop-results {args.bop_results}: no such file")
    if not (args.root / args.split).is_dir():
        p.error(f"--root {args.root}: no {args.split}/ split folder")
    dataset = BOPDataset(args.root, args.split)
    points = model_arrays(dataset.models, NUM_POINTS, 0)["points"]
    paired = pair_with_ground_truth(read_bop_results(args.bop_results), args.root / args.split)
    head = ["class", "objects", f"> {args.threshold:.0f}° (%)", "ADD AUC measured"]
    head += [f"half turn about {a} undone" for a in HALF_TURNS]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for c, obj_id in enumerate(dataset.obj_ids):
        if obj_id not in paired:
            continue
        e = paired[obj_id]
        r = undone_half_turns(e["R_gt"], e["t_gt"], e["R_pred"], e["t_pred"], points[c],
                              args.threshold)  # fmt: skip
        row = [dataset.models["names"][c], str(len(e["R_gt"])), f"{r['turned_over']:.1f}"]
        row += [f"{r['measured']:.1f}"] + [f"{r[f'undone_{a}']:.1f}" for a in HALF_TURNS]
        print("| " + " | ".join(row) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
