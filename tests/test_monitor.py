"""What a run shows and keeps (``transpose_jax/monitor.py``): metrics.jsonl, its rates, the curve
plots and TensorBoard."""

from __future__ import annotations

import json
import pathlib
import sys
import time
import types

import pytest

from transpose_jax import monitor
from transpose_jax.config import ConfigError


def test_metrics_file_resume_and_plots(tmp_path):
    """Rows after the resumed step are dropped; a torn last line (killed run) is skipped."""
    f = monitor.MetricsFile(tmp_path / "metrics.jsonl")
    for step in (5, 10, 15):
        f.append({"step": step, "split": "train", "loss": 10.0 / step, "class": 1.0 / step})
    f.append({"step": 10, "split": "val", "loss": 2.0, "add_s_auc": 40.0})
    with f.path.open("a") as out:
        out.write('{"step": 20, "spl')
    assert [r["step"] for r in f.rows()] == [5, 10, 15, 10]
    f.truncate_after(10)
    assert [(r["step"], r["split"]) for r in f.rows()] == [(5, "train"), (10, "train"),
                                                           (10, "val")]  # fmt: skip
    written = monitor.plot_curves(f.rows(), tmp_path / "plots")
    assert sorted(pathlib.Path(p).name for p in written) == ["accuracy.png", "loss.png"]
    assert all(pathlib.Path(p).stat().st_size > 1000 for p in written)


def test_tensorboard_without_a_writer_names_the_flag():
    for module in ("tensorboardX", "torch.utils.tensorboard"):
        try:
            __import__(module)
            pytest.skip(f"{module} is installed")
        except ImportError:
            pass
    with pytest.raises(ConfigError, match=r"config\.train\.tensorboard=True"):
        monitor.tensorboard_writer("unused")


def test_rates_leave_the_first_steps_compile_out(tmp_path):
    """The first step's time holds the compile: the first row's steps/s counted it (16.5 against
    96 a second in a review's probe); the rates now start after that step."""
    m = monitor.Monitor(tmp_path, total_steps=10, start_step=0, batch_size=4)
    time.sleep(0.3)  # "the compile", before the first step's update
    m.update(1, {"loss": 1.0}, data_wait_s=0.0)
    for step in range(2, 6):
        time.sleep(0.01)
        m.update(step, {"loss": 1.0}, data_wait_s=0.0)
    row = m.write_train(5)
    assert 30 < row["steps_per_s"] < 400 and row["images_per_s"] == pytest.approx(
        4 * row["steps_per_s"]
    )  # 4 timed steps of ~10 ms; with the 0.3 s "compile" it would be below 16
    m.update(6, {"loss": 1.0}, data_wait_s=0.0)
    assert m.write_train(6)["steps_per_s"] > 0  # the next intervals count every step
    m.close()


def test_metrics_rows_are_strict_json(tmp_path):
    """A NaN or inf scalar was written as NaN / Infinity, which strict parsers (jq) refuse."""
    m = monitor.Monitor(tmp_path, total_steps=10, start_step=0, batch_size=1)
    m.write(3, "val", {"loss": float("nan"), "add_auc": float("inf"), "depth_a1": 97.0})
    m.close()

    def refuse(name: str) -> None:
        raise ValueError(f"not JSON: {name}")

    (line,) = (tmp_path / "metrics.jsonl").read_text().splitlines()
    row = json.loads(line, parse_constant=refuse)
    assert row["loss"] is None and row["add_auc"] is None and row["depth_a1"] == 97.0
    assert monitor.plot_curves([row], tmp_path / "plots")  # a null is skipped, as a NaN was


def test_a_resumed_run_purges_tensorboards_later_events(tmp_path, monkeypatch):
    """metrics.jsonl is cut back to the restored step; TensorBoard kept the earlier run's later
    steps beside the new ones (a step twice); the resumed writer now purges from its next step."""
    made = []

    class Writer:
        def __init__(self, log_dir: str, purge_step: int | None = None):
            made.append((log_dir, purge_step))

        def close(self) -> None:
            pass

    monkeypatch.setitem(sys.modules, "tensorboardX", types.SimpleNamespace(SummaryWriter=Writer))
    for start in (0, 20):
        monitor.Monitor(tmp_path, total_steps=40, start_step=start, batch_size=1,
                        tensorboard=True).close()  # fmt: skip
    assert made == [(str(tmp_path / "tensorboard"), None), (str(tmp_path / "tensorboard"), 21)]


def test_train_rows_average_and_time_the_interval(tmp_path, monkeypatch):
    """A fake clock: step 1 (compile) ends at 10 s; steps 2-3 at 11, 12 s with 0.25 s of loader
    wait each; 1 s of validation excluded; the row is written at 14 s: 2 timed steps in 3 s."""
    now = [0.0]
    monkeypatch.setattr(monitor.time, "perf_counter", lambda: now[0])
    m = monitor.Monitor(tmp_path, total_steps=10, start_step=0, batch_size=4)
    for step, t, loss, wait in ((1, 10.0, 3.0, 5.0), (2, 11.0, 1.0, 0.25), (3, 12.0, 2.0, 0.25)):
        now[0] = t  # (step 1, the compile step: its wait is not counted)
        m.update(step, {"loss": loss}, data_wait_s=wait)
    m.exclude(1.0)
    now[0] = 14.0
    row = m.write_train(3)
    m.close()
    assert row["loss"] == pytest.approx(2.0)  # the mean of 3, 1, 2
    assert row["steps_per_s"] == pytest.approx(2 / 3)
    assert row["images_per_s"] == pytest.approx(8 / 3)
    assert row["data_wait_share"] == pytest.approx(0.5 / 3)
