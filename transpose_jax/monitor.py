"""What a training run shows and writes: progress bar, ``metrics.jsonl``, curve PNGs, TensorBoard.

Everything goes under the run's workdir:

- ``metrics.jsonl``: one JSON object per logged step and split, e.g.
  ``{"step": 200, "split": "train", "loss": 1.92, "class": 0.41, ..., "lr": 9.6e-05,
  "steps_per_s": 1.8, "images_per_s": 14.4, "data_wait_share": 0.03, "time": 1765619000.0}``
  (train rows average the steps since the previous row; ``split: "val"`` rows hold the validation
  loss and accuracies). On resume, rows after the restored step are dropped, so the file never
  holds a step twice.
- ``plots/loss.png`` and ``plots/accuracy.png``: loss and accuracy against the iteration, the
  paper's Fig. 3 (TransPose, arXiv 2307.05561), redrawn from ``metrics.jsonl``.
- ``tensorboard/``: event files, only with ``config.train.tensorboard=True`` and an installed
  writer (``tensorboardX``, or ``torch.utils.tensorboard`` with ``tensorboard``).
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import time
from collections.abc import Mapping, Sequence
from typing import Any

import tqdm
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from transpose_jax.config import ConfigError

#: Train-row keys drawn on the loss plot when present (the detector's and the depth network's).
LOSS_KEYS = ("loss", "class", "patch", "pose", "depth", "depth_l1", "depth_gradient")
#: Validation keys drawn on the accuracy plot when present (percent).
ACCURACY_KEYS = ("add_s_auc", "add_auc", "accuracy_01d", "depth_a1")


class MetricsFile:
    """Append-only ``metrics.jsonl`` that can be cut back to a resumed step."""

    def __init__(self, path: str | pathlib.Path):
        self.path = pathlib.Path(path)

    def rows(self) -> list[dict[str, Any]]:
        """Every row, in file order (a torn last line from a killed run is skipped)."""
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return out

    def truncate_after(self, step: int) -> None:
        """Drop the rows of steps after ``step`` (written after the checkpoint we resume from)."""
        rows = [r for r in self.rows() if r.get("step", 0) <= step]
        tmp = self.path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
        os.replace(tmp, self.path)

    def append(self, row: Mapping[str, Any]) -> None:
        """Add one row (a JSON object, strict: no NaN) to the end of the file."""
        with self.path.open("a") as f:
            f.write(json.dumps(dict(row), allow_nan=False) + "\n")


def _finite(rows: Sequence[Mapping[str, Any]], split: str, key: str) -> tuple[list, list]:
    xs, ys = [], []
    for r in rows:
        v = r.get(key)
        if r.get("split") == split and isinstance(v, int | float) and math.isfinite(v):
            xs.append(r["step"])
            ys.append(v)
    return xs, ys


def plot_curves(rows: Sequence[Mapping[str, Any]], out_dir: str | pathlib.Path) -> list[str]:
    """Draw ``loss.png`` (train terms, val loss; log scale) and ``accuracy.png`` (val, %).

    Each PNG is written to a temporary name and renamed, so a reader never sees half a file.
    Returns the paths written (a plot with nothing to draw yet is skipped).
    """
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    specs = (
        ("loss.png", "loss", True, [("train", k) for k in LOSS_KEYS] + [("val", "loss")]),
        ("accuracy.png", "accuracy (%)", False, [("val", k) for k in ACCURACY_KEYS]),
    )
    for name, ylabel, log_scale, series in specs:
        fig = Figure(figsize=(6.4, 4.0), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        drawn = 0
        for split, key in series:
            xs, ys = _finite(rows, split, key)
            if not xs:
                continue
            positive = all(y > 0 for y in ys)
            ax.plot(xs, ys, label=f"{split} {key}", linewidth=1.5 if key == "loss" else 1.0,
                    marker="o" if split == "val" else None, markersize=3)  # fmt: skip
            drawn += 1
            log_scale = log_scale and positive
        if not drawn:
            continue
        if log_scale:
            ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = out_dir / name
        tmp = out_dir / f".{name}.tmp.png"
        fig.savefig(tmp)
        os.replace(tmp, path)
        written.append(str(path))
    return written


def summary_writer_class() -> type:
    """TensorBoard's ``SummaryWriter`` from an installed, maintained package: ``tensorboardX``,
    or ``torch.utils.tensorboard`` (with ``tensorboard``). ``bin/train`` asks before it makes the
    run folder.

    Raises:
      ConfigError: neither can be imported; the message names the flag that asked for it.
    """
    try:
        from tensorboardX import SummaryWriter  # type: ignore[import-not-found]
    except ImportError:
        try:
            from torch.utils.tensorboard import SummaryWriter  # type: ignore[import-not-found]
        except ImportError:
            raise ConfigError(
                "config.train.tensorboard=True needs an event writer: install tensorboardX "
                "(or tensorboard with torch), or leave the flag off; metrics.jsonl and "
                "plots/*.png are written either way"
            ) from None
    return SummaryWriter


def tensorboard_writer(log_dir: str | pathlib.Path, purge_step: int | None = None) -> Any:
    """A TensorBoard ``SummaryWriter`` (:func:`summary_writer_class`); with ``purge_step`` (a
    resumed run's first new step) TensorBoard drops the earlier run's events from that step on,
    as ``metrics.jsonl`` is cut back, so no step shows twice.

    Raises:
      ConfigError: no writer is installed.
    """
    return summary_writer_class()(str(log_dir), purge_step=purge_step)


class Monitor:
    """Progress bar, per-interval averages, ``metrics.jsonl``, plots and TensorBoard of one run.

    Args:
      workdir: the run folder.
      total_steps: ``config.train.steps`` (for the bar's ETA).
      start_step: the restored step (0 for a fresh run); later rows of ``metrics.jsonl`` are cut.
      batch_size: images per step (for images/s).
      tensorboard: also write TensorBoard events.
      enabled: False on every process but the first of a multi-host run (nothing is shown/written).
    """

    def __init__(
        self,
        workdir: str | pathlib.Path,
        *,
        total_steps: int,
        start_step: int,
        batch_size: int,
        tensorboard: bool = False,
        enabled: bool = True,
    ):
        self.workdir = pathlib.Path(workdir)
        self.enabled = enabled
        self.batch_size = batch_size
        self.file = MetricsFile(self.workdir / "metrics.jsonl")
        self._sums: dict[str, float] = {}
        self._count = 0
        self._wait = 0.0
        self._t0 = time.perf_counter()
        # the first step's time holds the compile: its interval's rates start after it
        self._uncounted: int | None = None
        self._writer = None
        self._bar = None
        if not enabled:
            return
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.file.truncate_after(start_step)
        if tensorboard:
            purge = start_step + 1 if start_step > 0 else None
            self._writer = tensorboard_writer(self.workdir / "tensorboard", purge_step=purge)
        self._bar = tqdm.tqdm(
            total=total_steps,
            initial=start_step,
            unit="step",
            dynamic_ncols=True,
            mininterval=0.5,
            disable=None,  # off when stderr is not a terminal (logs, CI)
            desc="train",
        )

    def update(self, step: int, scalars: Mapping[str, float], *, data_wait_s: float) -> None:
        """Record the host scalars of ``step`` and the time spent waiting on the loader for it."""
        for k, v in scalars.items():
            self._sums[k] = self._sums.get(k, 0.0) + float(v)
        self._count += 1
        if self._uncounted is None:  # the run's first step, compile included: rates start here
            self._t0, self._uncounted = time.perf_counter(), 1
        else:
            self._wait += data_wait_s
        if self._bar is not None:
            self._bar.update(step - self._bar.n)
            self._bar.set_postfix(loss=f"{float(scalars.get('loss', math.nan)):.4g}", refresh=False)

    @property
    def unwritten_steps(self) -> int:
        """How many steps :meth:`update` counted since the last :meth:`write_train`."""
        return self._count

    def write_train(self, step: int, extra: Mapping[str, float] = ()) -> dict[str, float]:
        """Write the average of the steps since the last call, with rates; returns the row."""
        now = time.perf_counter()
        elapsed = max(now - self._t0, 1e-9)
        n = max(self._count, 1)
        row = {k: v / n for k, v in self._sums.items()}
        row.update(dict(extra))
        timed = self._count - (self._uncounted or 0)
        if timed > 0:  # (an interval of the first step alone has no rate)
            row.update(
                steps_per_s=timed / elapsed,
                images_per_s=timed * self.batch_size / elapsed,
                data_wait_share=min(1.0, self._wait / elapsed),
            )
        self._sums, self._count, self._wait, self._t0 = {}, 0, 0.0, now
        self._uncounted = 0 if self._uncounted is not None else None
        self.write(step, "train", row)
        return row

    def write(self, step: int, split: str, scalars: Mapping[str, float]) -> None:
        """Append one row to ``metrics.jsonl`` (and TensorBoard) for ``split``."""
        if not self.enabled:
            return
        row: dict[str, Any] = {"step": int(step), "split": split}
        # strict JSON: a non-finite value is null (the plots skip it)
        row.update({k: float(v) if math.isfinite(float(v)) else None for k, v in scalars.items()})
        row["time"] = time.time()
        self.file.append(row)
        if self._writer is not None:
            for k, v in scalars.items():
                self._writer.add_scalar(f"{split}/{k}", float(v), int(step))
            self._writer.flush()

    def plot(self) -> list[str]:
        """Redraw ``plots/*.png`` from ``metrics.jsonl``."""
        if not self.enabled:
            return []
        return plot_curves(self.file.rows(), self.workdir / "plots")

    def exclude(self, seconds: float) -> None:
        """Leave ``seconds`` of non-training work (validation, plotting) out of the rates."""
        self._t0 += seconds

    def close(self) -> None:
        """Close the progress bar and the TensorBoard writer, if any."""
        if self._bar is not None:
            self._bar.close()
        if self._writer is not None:
            self._writer.close()
