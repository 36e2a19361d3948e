"""``bin/train`` on two processes: ``jax.distributed`` on localhost, one CPU device each, their
collectives over gloo, one shared ``--workdir`` — the README's multi-host command on one machine.
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
import re
import signal
import socket
import subprocess
import sys
import time

import pytest
from tiny_runs import REPO

FLAGS = (
    "--config.train.steps=10", "--config.train.checkpoint_every=5",
    "--config.train.eval_every=5", "--config.train.log_every=5",
    "--config.train.keep_checkpoints=100",  # every saved step stays, to be listed
)  # fmt: skip


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _start(workdir: pathlib.Path, data_root: pathlib.Path, *flags: str) -> list[subprocess.Popen]:
    """Start the tiny config on processes 0 and 1 (``flags`` after :data:`FLAGS`)."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env["XLA_FLAGS"] = " ".join(  # one device per process
        f for f in env.get("XLA_FLAGS", "").split() if "host_platform_device_count" not in f
    )
    address = f"localhost:{_free_port()}"
    command = [sys.executable, str(REPO / "bin" / "train"), "--config",
               str(REPO / "configs" / "tiny.py"), "--workdir", str(workdir),
               "--coordinator-address", address, "--num-processes", "2",
               f"--config.data.root={data_root}", *FLAGS, *flags]  # fmt: skip
    pipes = dict(stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
    return [subprocess.Popen([*command, "--process-id", str(i)], **pipes) for i in range(2)]


def _finish(procs: list[subprocess.Popen], status: int = 0) -> list[str]:
    """Both processes' logs, once both exit with ``status``; a hang fails at the timeout."""
    logs = []
    try:
        for proc in procs:
            logs.append(proc.communicate(timeout=420)[1])
    finally:
        for proc in procs:
            if proc.poll() is None:  # one process failed and the other waits for it
                proc.kill()
                proc.communicate()
    for i, (proc, log) in enumerate(zip(procs, logs, strict=True)):
        assert proc.returncode == status, f"process {i} exited {proc.returncode}:\n{log[-4000:]}"
    return logs


def _all_rows(workdir: pathlib.Path) -> list[dict]:
    path = workdir / "metrics.jsonl"
    lines = path.read_text().splitlines() if path.is_file() else []
    return [json.loads(line) for line in lines if line.endswith("}")]


def _rows(workdir: pathlib.Path, step: int) -> dict[str, dict]:
    return {r["split"]: r for r in _all_rows(workdir) if r["step"] == step}


@pytest.mark.slow
def test_two_processes_train_resume_past_a_damaged_step_and_stop_together(tmp_path):
    """Two processes train 10 steps; the newest checkpoint is then damaged and the same command
    with more steps resumes both from step 5, sets step 10 aside and reaches the same step-10
    losses (a constant learning rate: the longer schedule does not change the first 10 steps).
    Before the fixes, each process's loader refused process 0's saved position ("loader state
    process_index=0 does not match this loader's 1"), and process 1 re-saving step 10 hit orbax's
    StepAlreadyExistsError, not having seen process 0 set the damaged folder aside; in both cases
    the other process hung. Past step 15 a SIGINT to one process stops both after the same step,
    one or two steps later, saved (one run, one compile, for both halves)."""
    workdir, data_root = tmp_path / "run", tmp_path / "fruit_tiny"
    constant = "--config.optimizer.schedule=constant"
    logs = _finish(_start(workdir, data_root, constant))
    assert all("on 2 device(s)" in log for log in logs)
    straight = _rows(workdir, 10)
    assert set(straight) == {"train", "val"}
    assert json.loads((workdir / "calibration.json").read_text())["objects"] > 0

    for p in (workdir / "checkpoints" / "10" / "state").rglob("*"):
        if p.is_file() and p.parent.name == "d":
            p.write_bytes(b"\0" * p.stat().st_size)
    # SIGINT to process 1 alone, as a scheduler's signals reach hosts at different steps: both
    # stop at one step and save it (process 1 alone used to stop, and both hung).
    procs = _start(workdir, data_root, constant, "--config.train.steps=400")
    deadline = time.monotonic() + 300
    while not any(r["step"] >= 15 for r in _all_rows(workdir)) and time.monotonic() < deadline:
        assert all(p.poll() is None for p in procs), "a process exited before step 15"
        time.sleep(0.2)
    procs[1].send_signal(signal.SIGINT)
    logs = _finish(procs, status=130)
    assert "checkpoint step 10 moved aside" in logs[0]
    assert all("resumed from" in log and "at step 5 of 400" in log for log in logs)
    resumed = _rows(workdir, 10)
    for split in ("train", "val"):
        for key in ("loss", "detection", "depth"):
            want = pytest.approx(straight[split][key], rel=1e-5)
            assert resumed[split][key] == want, (split, key)
    stops = [re.findall(r"interrupted at step (\d+)", log) for log in logs]
    assert stops[0] == stops[1] and len(stops[0]) == 1, stops
    stop = int(stops[0][0])
    # one or two steps after the signal (the processes used to agree at the log steps only)
    signalled = int(re.search(r"SIGINT during step (\d+): saving a checkpoint", logs[1])[1])
    assert 15 <= signalled < stop <= signalled + 2 < 400, (signalled, stop)
    saved = {p.name for p in (workdir / "checkpoints").iterdir()}
    every_5 = {str(s) for s in range(10, stop + 1, 5)}
    assert saved == {"5", "10.damaged", *every_5, str(stop)}, saved


@pytest.mark.slow
def test_an_unreadable_image_on_one_process_stops_both_at_once(tmp_path):
    """One process meets a corrupt image in its shard of a batch and exits at once (status 2,
    naming the file); the other, blocked in that step's collectives, then fails and exits (1).
    Before, the first waited at JAX's at-exit shutdown barrier for the other, and the other in
    its collectives for it, for 5 minutes: the communicate timeout of 150 s fails that. The
    depth network alone trains: the data path is the same, and its step compiles in a third of
    the time of both networks' (75 s of the suite's wall time became 35 s)."""
    from transpose_jax.config import load_config
    from transpose_jax.data.pipeline import build_dataset

    workdir, data_root = tmp_path / "run", tmp_path / "fruit_tiny"
    config = load_config(str(REPO / "configs" / "tiny.py"), [f"data.root={data_root}"])
    build_dataset(config.data, "train")  # renders the dataset
    images = sorted((data_root / "train").glob("*/rgb/*.png"))
    bad = images[len(images) // 2]  # read in the first epoch, not in the first batch
    bad.write_bytes(b"not a png")
    procs = _start(workdir, data_root, "--config.train.steps=400", "--config.train.stage=depth")
    logs = [""] * 2
    try:
        logs = [proc.communicate(timeout=150)[1] for proc in procs]
    finally:
        for proc in procs:
            if proc.poll() is None:  # waiting for the failed one: the defect this test is about
                proc.kill()
                proc.communicate()
    failed = [i for i, log in enumerate(logs) if f"{bad}: cannot decode the image" in log]
    assert len(failed) == 1, [log[-2000:] for log in logs]
    (i,) = failed
    assert procs[i].returncode == 2, logs[i][-2000:]
    assert "Traceback" not in logs[i]  # a dataset error is one line, as on one host
    # the other's collective fails when the first exits ("Connection closed by peer", gloo)
    assert procs[1 - i].returncode == 1, logs[1 - i][-2000:]
    for j in (i, 1 - i):
        assert f"process {j} of 2 stopped without the other processes" in logs[j]


def test_an_error_on_one_of_several_processes_saves_nothing(monkeypatch, caplog):
    """The after-error save is collective: on one process of several it would wait for processes
    that are in the next step, so it is skipped with a line naming the newest checkpoint."""
    from transpose_jax import train as train_lib

    calls = []
    monkeypatch.setattr(train_lib.jax, "process_count", lambda: 2)
    monkeypatch.setattr(train_lib.jax, "process_index", lambda: 1)
    with caplog.at_level(logging.ERROR, logger="transpose_jax.train"):
        train_lib._save_after_failure(
            OSError("unreadable image"), lambda: calls.append("resolve"), calls.append,
            state=None, saved_step=500, ckpt=None,
        )  # fmt: skip
    assert calls == []
    assert "OSError on process 1: no checkpoint saved after it" in caplog.text
    assert "the newest started is step 500" in caplog.text
