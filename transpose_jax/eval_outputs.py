"""What ``bin/evaluate`` writes: the paper's tables (Tables I-III as Markdown, CSV and JSON),
``results.json`` (strict JSON), ``bop_results.csv`` in the BOP challenge format, and the
clean-up of what an earlier evaluation in the same folder wrote; the plots are
:mod:`transpose_jax.eval_plots`'. The figures themselves are :mod:`transpose_jax.evaluate`'s.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from transpose_jax import metrics
from transpose_jax.atomic import write_atomic

log = logging.getLogger(__name__)

#: Under this many images the tables say that the bootstrap interval means little: resampling
#: one image gives a single value, two images of one class each span 0 to 95.
FEW_INTERVAL_IMAGES = 20


def _table(headers: Sequence[str], body: Sequence[Sequence[Any]], digits: int = 2) -> str:
    def fmt(v):  # a figure of no object (a class whose every instance was missed): a dash
        if isinstance(v, float):
            return f"{v:.{digits}f}" if np.isfinite(v) else "–"
        return str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join(" --- " for _ in headers) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in body]
    return "\n".join(lines)


def pose_table(results: Mapping[str, Any], metric: str) -> tuple[list[str], list[list[Any]]]:
    """Tables II / III: per-object ``metric`` (add_auc or add_s_auc) without and with refinement."""
    headers = ["object", f"{metric} (t2, no refinement)", f"{metric} (t, refined)"]
    body = []
    for name in results["refined"]["classes"]:
        body.append(
            [
                name,
                results["unrefined"]["classes"][name][metric],
                results["refined"]["classes"][name][metric],
            ]
        )
    body.append(
        [
            "class mean",
            results["unrefined"]["class_mean"].get(metric, float("nan")),
            results["refined"]["class_mean"].get(metric, float("nan")),
        ]
    )
    body.append(
        [
            "all objects (pooled)",
            results["unrefined"]["pooled"].get(metric, float("nan")),
            results["refined"]["pooled"].get(metric, float("nan")),
        ]
    )
    return headers, body


def error_table(results: Mapping[str, Any]) -> tuple[list[str], list[list[Any]]]:
    """Per-object rotation error (mean, median, :data:`metrics.ROTATION_SHARES`; the rotation is the
    regressed one with or without refinement) and mean translation error of t2 and of the refined
    t, in cm — not a table of the paper: where the ADD is low, it tells a rotation at chance level
    from a half-turn ambiguity or a translation error."""
    headers = ["object", "mean rotation error (°)", "median (°)", "< 15° (%)", "< 30° (%)",
               "> 150° (%)", "translation error t2 (cm)", "refined t (cm)"]  # fmt: skip
    rows = list(results["refined"]["classes"])
    if results["refined"]["pooled"]:  # empty when the split has no object
        rows.append("all objects (pooled)")
    body = []
    for name in rows:
        key = ("pooled",) if name == "all objects (pooled)" else ("classes", name)
        refined, unrefined = results["refined"], results["unrefined"]
        for k in key:
            refined, unrefined = refined[k], unrefined[k]
        body.append([
            name, refined["mean_rot_deg"], refined["median_rot_deg"],
            *(refined[k] for k in metrics.ROTATION_SHARES),
            unrefined["mean_trans_m"] * 100, refined["mean_trans_m"] * 100,
        ])  # fmt: skip
    return headers, body


def format_tables(results: Mapping[str, Any]) -> str:
    """Table I (depth), Tables II/III (ADD, ADD-S) and the pose error table as Markdown."""
    parts = []
    if results["depth"]:
        parts.append("Table I: depth errors (Eigen et al.; relative errors divide by the GT)")
        # three decimals, as depth papers print them (0.058 and 0.064 are both 0.06 at two)
        parts.append(
            _table(metrics.DEPTH_METRICS, [[results["depth"][k] for k in metrics.DEPTH_METRICS]], 3)
        )
    c = results["counts"]
    if "refined" not in results:  # a depth network's run
        parts.append(f"{c['images']} images, {c['frames_per_second']:.1f} frames/s")
        return "\n\n".join(parts + _checkpoint_line(results))
    for title, metric in (
        ("Table II: ADD AUC (%)", "add_auc"),
        ("Table III: ADD-S AUC (%)", "add_s_auc"),
    ):
        parts.append(title)
        parts.append(_table(*pose_table(results, metric)))
    parts.append("Pose errors of the detected objects (not a table of the paper)")
    parts.append(_table(*error_table(results)))
    if not c.get("refinement", True):
        parts.append("No depth network in this run: the refined t is the regressed t2.")
    spans = []
    for metric, name in (("add_auc", "ADD"), ("add_s_auc", "ADD-S")):
        pair = [
            results[k].get("class_mean_interval", {}).get(metric) for k in ("unrefined", "refined")
        ]
        if all(pair):
            spans.append(f"{name} t2 {pair[0][0]:.2f}–{pair[0][1]:.2f}, refined "
                         f"{pair[1][0]:.2f}–{pair[1][1]:.2f}")  # fmt: skip
    if spans:
        few = (
            f" — from {c['images']} images only, too few for the interval to mean much"
            if c["images"] < FEW_INTERVAL_IMAGES
            else ""
        )
        parts.append(
            "Class mean, 95 % bootstrap interval (test images resampled): " + "; ".join(spans) + few
        )
    fallbacks = f"{c['t1_fallbacks']} depth fallbacks to t2, " if c.get("refinement", True) else ""
    parts.append(
        f"{c['images']} images, {c['objects']} objects, {c['misses']} missed, "
        f"{fallbacks}{c['frames_per_second']:.1f} frames/s"
    )
    return "\n\n".join(parts + _checkpoint_line(results))


def _checkpoint_line(results: Mapping[str, Any]) -> list[str]:
    """The tables' last line: the checkpoint step scored, whose parameters and where the
    refinement's weights came from (none for results written before ``results.json`` recorded
    them)."""
    ckpt = results.get("checkpoint")
    if not ckpt:
        return []
    whose = {"average": "their moving average (optimizer.ema_decay)", "own": "the step's own"}
    line = f"Checkpoint step {ckpt['step']}, parameters: {whose[ckpt['parameters']]}"
    if results.get("refinement"):
        line += f"; refinement: {results['refinement']['source']}"
    return [line]


def check_out_dir(out_dir: pathlib.Path, what: str) -> None:
    """Refuse, before the evaluation runs, an output folder that is a file or lies under one,
    or one where an output file's name (:data:`OUTPUT_FILES`, ``traces``) is taken by a folder
    (a file): each would fail only after the whole evaluation.

    Raises:
      ConfigError: naming ``what`` (``--out``) and the path.
    """
    from transpose_jax import config as config_lib

    if out_dir.exists() and not out_dir.is_dir():
        raise config_lib.ConfigError(f"{what} {out_dir}: a file, not a folder")
    above = next((p for p in out_dir.absolute().parents if p.exists()), None)
    if above is not None and not above.is_dir():
        raise config_lib.ConfigError(f"{what} {out_dir}: lies under {above}, a file")
    if (out_dir / "traces").exists() and not (out_dir / "traces").is_dir():
        raise config_lib.ConfigError(
            f"{what} {out_dir}: holds a file 'traces' where the per-class figures' folder goes"
        )
    taken = [n for n in OUTPUT_FILES if (out_dir / n).is_dir()]
    if taken:
        raise config_lib.ConfigError(
            f"{what} {out_dir}: holds folders where the evaluation writes files: {', '.join(taken)}"
        )


#: The files an evaluation writes (besides ``traces/<class>.png``): those an earlier evaluation
#: left in the folder that this one does not write again are removed, no other file is touched.
OUTPUT_FILES = (
    "results.json", "tables.md", "table_add.csv", "table_add.json", "table_add_s.csv",
    "table_add_s.json", "table_depth.csv", "table_depth.json", "bop_results.csv",
    "accuracy_curves.png", "overlays.png", "depth.png",
)  # fmt: skip


def write_all(out_dir, results, rows, models, samples, dataset) -> None:
    """Write results.json (first), the tables and the plots into ``out_dir``, each file whole or
    not at all, then remove what an earlier evaluation there wrote that this one did not (traces
    of classes this one has no hit of, a depth run's table_depth): :data:`OUTPUT_FILES` and
    ``traces/*.png`` only — the folder's other files are the user's and stay."""
    from transpose_jax import eval_plots

    out_dir.mkdir(parents=True, exist_ok=True)
    written = _write_files(out_dir, results, rows, dataset)
    written += eval_plots.write_plots(out_dir, results, rows, models, samples)
    kept = {pathlib.Path(p).resolve() for p in written}
    traces = out_dir / "traces"
    stale = [out_dir / name for name in OUTPUT_FILES]
    stale += sorted(traces.glob("*.png")) if traces.is_dir() else []
    for path in stale:
        if path.is_file() and path.resolve() not in kept:
            path.unlink()


def _csv_text(rows: Sequence[Sequence[Any]]) -> str:
    buffer = io.StringIO()
    csv.writer(buffer).writerows(rows)
    return buffer.getvalue()


def _write_files(out_dir, results, rows, dataset) -> list[pathlib.Path]:
    """results.json, tables.md, the table CSV / JSON files and bop_results.csv (each through
    ``write_atomic``); returns their paths."""
    public = {
        k: ({kk: vv for kk, vv in v.items() if kk != "errors"} if isinstance(v, dict) else v)
        for k, v in results.items()
    }
    files = {"results.json": strict_json(public)}
    text = format_tables(public)
    files["tables.md"] = text + "\n"
    print(text)
    for name, metric in (("table_add", "add_auc"), ("table_add_s", "add_s_auc")):
        if "refined" not in public:
            break
        headers, body = pose_table(public, metric)
        files[f"{name}.csv"] = _csv_text([headers, *body])
        files[f"{name}.json"] = strict_json([dict(zip(headers, r, strict=True)) for r in body])
    if public["depth"]:
        files["table_depth.csv"] = _csv_text(
            [metrics.DEPTH_METRICS, [public["depth"][k] for k in metrics.DEPTH_METRICS]]
        )
        files["table_depth.json"] = strict_json(public["depth"])
    if "refined" in public and getattr(dataset, "bop_model_frame", True):
        files["bop_results.csv"] = _bop_csv(rows, dataset)
    elif "refined" in public:
        log.info("bop_results.csv not written: these poses are in the original YCB-Video models' "
                 "frame, and BOP's ycbv models are recentred on their bounding boxes; evaluate "
                 "the BOP layout (data.dataset=bop) for the BOP toolkit")  # fmt: skip
    for name, content in files.items():
        write_atomic(out_dir / name, content)
    return [out_dir / name for name in files]


def strict_json(value: Any) -> str:
    """``value`` as strict JSON (RFC 8259 has no NaN): a figure of no object — the rotation
    figures of a class whose every object was missed, a class mean over no class — is ``null``,
    as the Markdown tables show a dash."""

    def clean(v):
        if isinstance(v, Mapping):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    return json.dumps(clean(value), indent=1, allow_nan=False)


def _bop_csv(rows: Mapping[str, np.ndarray], dataset: Any) -> str:
    """The BOP challenge results format: scene_id,im_id,obj_id,score,R,t,time (R row-major,
    space-separated; t in mm; time in seconds per image)."""
    obj_ids = getattr(dataset, "obj_ids", None)
    lines = [["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]]
    for i in np.nonzero(rows["hit"])[0] if len(rows["hit"]) else []:
        parts = str(rows["id"][i]).split("/")
        scene, im = (int(parts[-2]), int(parts[-1])) if len(parts) >= 2 else (0, i)
        label = int(rows["label"][i])
        obj = obj_ids[label] if obj_ids is not None else label + 1
        R = " ".join(f"{v:.6f}" for v in np.asarray(rows["R"][i]).reshape(-1))
        t = " ".join(f"{v * 1000:.3f}" for v in np.asarray(rows["t"][i]))
        lines.append([scene, im, obj, f"{rows['score'][i]:.4f}", R, t, f"{rows['time'][i]:.4f}"])
    return _csv_text(lines)
