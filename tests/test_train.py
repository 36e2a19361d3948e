"""Training loop: exact resume after Ctrl-C, overfitting a batch, the NaN guard, 1 vs 2 devices.

All tests share one task, configs/tiny.py (detector + depth network) with a constant learning
rate, so the train step compiles once. Records come from an in-memory dataset of coloured boxes.
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
import re
import signal
import subprocess
import sys
import textwrap

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_runs import OVERRIDES, REPO, BoxesDataset, boxes_data, stage_run

from transpose_jax import losses, run_folder, train_data
from transpose_jax import train as train_lib
from transpose_jax.checkpoint import Checkpointer
from transpose_jax.config import load_config
from transpose_jax.data import pipeline


class SigintDataset(BoxesDataset):
    """Sends the process a SIGINT (Ctrl-C) on the ``at``-th record read."""

    def __init__(self, at: int, **kw):
        super().__init__(**kw)
        self.at, self.reads = at, 0

    def __getitem__(self, i: int) -> dict:
        self.reads += 1
        if self.reads == self.at:
            os.kill(os.getpid(), signal.SIGINT)
        return super().__getitem__(i)


class NaNDataset(BoxesDataset):
    """Record ``index`` gets a NaN in ground-truth ``field`` the ``on_read``-th time it is read."""

    def __init__(self, index: int, on_read: int, field: str, **kw):
        super().__init__(**kw)
        self.index, self.on_read, self.field, self.reads = index, on_read, field, 0

    def __getitem__(self, i: int) -> dict:
        rec = super().__getitem__(i)
        if i == self.index:
            self.reads += 1
            if self.reads == self.on_read:
                rec[self.field] = rec[self.field].astype(np.float32)  # the image is uint8
                rec[self.field].reshape(-1)[0] = np.nan
        return rec


class BrokenDataset(BoxesDataset):
    """Record ``index`` raises OSError (an unreadable file) the ``on_read``-th time it is read."""

    def __init__(self, index: int, on_read: int, **kw):
        super().__init__(**kw)
        self.index, self.on_read, self.reads = index, on_read, 0

    def __getitem__(self, i: int) -> dict:
        if i == self.index:
            self.reads += 1
            if self.reads == self.on_read:
                raise OSError(f"boxes/{i:06d}: unreadable")
        return super().__getitem__(i)


@pytest.fixture(scope="module")
def tiny():
    config = load_config(REPO / "configs" / "tiny.py", OVERRIDES)
    return config, train_lib.build_task(config)


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    """The 2-device run of :func:`test_two_devices_match_one`, started in a subprocess as soon as
    the module starts, so its compile overlaps this process's (2 cores)."""
    out = tmp_path_factory.mktemp("two_devices") / "two.npz"
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    env = {**os.environ, "XLA_FLAGS": flags,
           "JAX_PLATFORMS": "cpu"}  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-c", TWO_DEVICES, str(REPO / "tests"), str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env,
    )  # fmt: skip
    yield proc, out
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


def _final_state(workdir: pathlib.Path, task, step: int):
    ck = Checkpointer(workdir / "checkpoints", keep=3)
    state, meta = ck.restore(train_lib.abstract_state(task, train_lib.make_mesh()), step=step)
    ck.close()
    return state, meta


@pytest.mark.slow
def test_interrupt_then_resume_equals_straight_run(tiny, two_devices, tmp_path, monkeypatch):
    """Interrupted mid-run, resumed, interrupted again in the last step's validation (it used
    to say it would stop, then calibrated anyway) and rerun to calibrate: the parameters, the
    data position and the calibration of a straight run."""
    config, task = tiny  # two_devices: started here to compile alongside this test
    straight = train_lib.train(config, tmp_path / "a", task=task,
                               datasets=boxes_data())  # fmt: skip
    assert straight["status"] == "done" and straight["step"] == 20

    interrupted = train_lib.train(config, tmp_path / "b", task=task,
                                  datasets=boxes_data(SigintDataset(at=21)))  # fmt: skip
    assert interrupted["status"] == "interrupted"
    stop = interrupted["step"]
    assert 0 < stop < 20
    assert Checkpointer(tmp_path / "b" / "checkpoints", keep=3).latest_step() == stop

    from transpose_jax import validation

    validate = validation.validate

    def validate_then_sigint(eval_step, state, *args, **kwargs):
        row = validate(eval_step, state, *args, **kwargs)
        if int(jax.device_get(state.step)) == 20:
            os.kill(os.getpid(), signal.SIGINT)
        return row

    monkeypatch.setattr(validation, "validate", validate_then_sigint)
    resumed = train_lib.train(config, tmp_path / "b", task=task,
                              datasets=boxes_data())  # fmt: skip
    assert resumed["status"] == "interrupted" and resumed["step"] == 20
    assert not (tmp_path / "b" / "calibration.json").exists()
    monkeypatch.undo()
    calibrated = train_lib.train(config, tmp_path / "b", task=task, datasets=boxes_data())
    assert calibrated["status"] == "done" and calibrated["step"] == 20

    # networks assembled (train.steps=0) into a trained run's folder: refused, saying so
    assemble = (*OVERRIDES, "train.steps=0", f"train.init_detector={tmp_path / 'b'}",
                f"train.init_depth={tmp_path / 'b'}")  # fmt: skip
    with pytest.raises(train_lib.config_lib.ConfigError,
                       match=r"a/checkpoints already holds a run trained to step 20, not networks "
                       r"from config\.train\.init_"):  # fmt: skip
        train_lib.train(load_config(REPO / "configs" / "tiny.py", assemble), tmp_path / "a",
                        task=task, datasets=boxes_data())  # fmt: skip

    a, meta_a = _final_state(tmp_path / "a", task, 20)
    b, meta_b = _final_state(tmp_path / "b", task, 20)
    assert meta_a["data"] == meta_b["data"]
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(leaves_a) == len(leaves_b) > 100
    for x, y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    rows = [
        json.loads(line) for line in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    ]
    steps = [r["step"] for r in rows if r["split"] == "train"]
    assert steps == sorted(set(steps)) and steps[-1] == 20
    assert stop % 5 and stop in steps  # the steps since the last log step (5) keep a row
    last_train = next(r for r in reversed(rows) if r["split"] == "train")
    assert {"loss", "class", "patch", "pose", "steps_per_s", "data_wait_share"} <= set(last_train)
    assert (tmp_path / "b" / "plots" / "loss.png").stat().st_size > 1000
    val = [r for r in rows if r["split"] == "val"]
    assert [r["step"] for r in val] == [10, 20]
    assert {"loss", "add_s_auc", "add_auc", "accuracy_01d", "depth_abs_rel"} <= set(val[-1])
    assert 0 <= val[-1]["add_s_auc"] <= 100
    calibration = json.loads((tmp_path / "b" / "calibration.json").read_text())
    assert calibration == json.loads((tmp_path / "a" / "calibration.json").read_text())
    assert 0 <= calibration["w1"] <= 1 and calibration["objects"] > 0
    assert (tmp_path / "b" / "models.json").is_file()
    # the training images' camera at the network input (64x64 as read, so K as it is)
    camera = json.loads((tmp_path / "b" / "camera.json").read_text())
    assert camera["image_size"] == [64, 64] and camera["fx"] == camera["fy"] == [60.0, 60.0]
    assert camera["K"] == [[60.0, 0.0, 32.0], [0.0, 60.0, 32.0], [0.0, 0.0, 1.0]]


def test_batch_norm_calibration_leaves_a_batchs_padding_out(tiny):
    """The same images, their right halves zero: marked as padding (a fit resize's) the depth
    network's frozen statistics count the real cells only, so they differ from those of the
    batch taken as all real."""
    config, task = tiny
    mesh = train_lib.make_mesh()
    with pipeline.build_loader(BoxesDataset(n=2, seed=3), config.data.to_dict(),
                               train=False) as loader:  # fmt: skip
        batch = dict(next(iter(loader)))
    w = batch["image"].shape[2]
    batch["image"] = batch["image"].copy()
    batch["image"][:, :, w // 2 :] = 0.0
    state = train_lib.init_state(task, mesh)
    real = train_lib.calibrate_batch_stats(task, state, batch, ["depth"], mesh)
    batch["mask"] = batch["mask"].copy()
    batch["mask"][:, :, w // 2 :] = False
    padded = train_lib.calibrate_batch_stats(task, state, batch, ["depth"], mesh)
    stem = ("backbone", "bn1", "mean")
    a = np.abs(np.asarray(flax.traverse_util.flatten_dict(real.batch_stats["depth"])[stem]))
    b = np.abs(np.asarray(flax.traverse_util.flatten_dict(padded.batch_stats["depth"])[stem]))
    # the zeros' cells (a conv of zeros is 0) halved the mean over the whole map
    assert b.mean() > 1.6 * a.mean()


@pytest.mark.slow
def test_overfits_a_fixed_batch(tiny):
    config, task = tiny
    mesh = train_lib.make_mesh()
    ds = BoxesDataset(n=2, seed=3)
    models = train_lib.device_models(
        pipeline.model_arrays(ds.models, config.data.num_points, 0), mesh
    )
    with pipeline.build_loader(ds, config.data.to_dict(), train=False) as loader:
        batch = train_lib.device_batch(next(iter(loader)), mesh)
    step = train_lib.make_train_step(config, task=task, mesh=mesh)
    state = train_lib.init_state(task, mesh)
    losses = []
    for _ in range(400):  # the loss is down tenfold after ~300 steps
        state, metrics = step(state, batch, models)
        losses.append(float(metrics["loss"]))
    first, last = losses[0], float(np.mean(losses[-10:]))
    assert last <= 0.1 * first, f"loss {first:.3f} -> {last:.3f}"


def test_nan_in_a_batch_stops_and_keeps_last_checkpoint(tiny, tmp_path):
    """A NaN ground-truth translation: the translation loss's safe norm keeps the loss finite,
    the gradients are not; the run stops at that step and keeps the previous checkpoint."""
    config, task = tiny
    # The record reads must be the loader's alone: no batch-norm calibration batch.
    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "train.calibrate_bn=false"))
    # read once by the start's camera sampling (camera.json), then by the loader: its third
    # epoch, steps 9..12, 4 per epoch
    ds = NaNDataset(index=5, on_read=4, field="t")
    with pytest.raises(train_lib.NonFiniteLossError) as info:
        train_lib.train(config, tmp_path / "nan", task=task, datasets=boxes_data(ds))
    message = str(info.value)
    match = re.search(r"step (\d+): non-finite grad_norm \(every loss term is finite", message)
    assert match, message
    assert 9 <= int(match.group(1)) <= 12, message
    assert "boxes/000005" in message and "step 5" in message
    ck = Checkpointer(tmp_path / "nan" / "checkpoints", keep=3)
    assert ck.all_steps() == [5]
    ck.close()
    state, _ = _final_state(tmp_path / "nan", task, 5)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state.params))
    ds = NaNDataset(index=5, on_read=2, field="t")  # the first epoch: before the first save
    with pytest.raises(train_lib.NonFiniteLossError, match="No checkpoint was saved yet in "):
        train_lib.train(config, tmp_path / "fresh", task=task, datasets=boxes_data(ds))
    # saved every step: the newest checkpoint holds the weights that gave the non-finite loss,
    # which may be the diverged ones: the message names the older step to resume from instead
    every = load_config(
        REPO / "configs" / "tiny.py",
        (*OVERRIDES, "train.calibrate_bn=false", "train.checkpoint_every=1"),
    )
    ds = NaNDataset(index=5, on_read=4, field="t")
    with pytest.raises(train_lib.NonFiniteLossError) as info:
        train_lib.train(every, tmp_path / "every", task=task, datasets=boxes_data(ds))
    failed = int(re.search(r"step (\d+): non-finite", str(info.value))[1])
    assert (
        f"step {failed - 1} in {tmp_path / 'every' / 'checkpoints'}, is kept (its weights "
        f"gave this step's loss: if a resume with a lower lr fails again at once, they had "
        f"diverged; move {tmp_path / 'every' / 'checkpoints' / str(failed - 1)} aside to "
        f"resume from step {failed - 2})"
    ) in str(info.value)


def test_regenerating_other_data_for_a_resume_is_refused_before_the_render(tiny, tmp_path):
    """data.regenerate=True with another data.seed rendered a new dataset over the run's own,
    then the resume was refused: the data the checkpoint trained on were gone."""
    _, task = tiny
    data = f"data.root={tmp_path / 'fruit'}"
    saved = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, data))
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(saved.to_json_best_effort())
    ck = Checkpointer(run / "checkpoints", keep=1, async_save=False)
    ck.save(5, {"step": np.int32(5)}, {"step": 5})
    ck.close()
    other = load_config(REPO / "configs" / "tiny.py",
                        (*OVERRIDES, data, "data.regenerate=True", "data.seed=1"))  # fmt: skip
    with pytest.raises(train_lib.config_lib.ConfigError,
                       match=r"config\.data\.regenerate=True would render data\.root anew for the "
                       r"run at step 5 in .*run, which trained on other data \(data\.seed \(0 -> "
                       r"1\)\)"):  # fmt: skip
        train_lib.train(other, run, task=task)
    assert not (tmp_path / "fruit").exists()  # nothing rendered


def test_errors_mid_run_and_in_the_calibration_lose_no_training(tiny, tmp_path, caplog):
    """An unreadable training image mid-run: the last finished step is saved before the error
    propagates, and the rerun resumes there (or, with ``train.steps`` at that step, calibrates the
    refinement there, even when the warmup is longer than that). An error in the calibration
    after the last step: the final state is already saved, and the rerun only calibrates."""
    config, task = tiny
    # warmup_steps: in the config (and so in the stopped run's config.json and the rerun's
    # schedule) past the stop; the shared task trains without it, saving a compile.
    extra = ("train.calibrate_bn=false", "train.checkpoint_every=100", "optimizer.warmup_steps=15")
    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, *extra))
    workdir = tmp_path / "run"
    # read once by the start's camera sampling, then by the loader: its third epoch, steps
    # 9..12, 4 per epoch
    broken = BrokenDataset(index=5, on_read=4)
    with pytest.raises(OSError, match="boxes/000005: unreadable"):
        train_lib.train(config, workdir, task=task, datasets=boxes_data(broken))
    ck = Checkpointer(workdir / "checkpoints", keep=3)
    saved = ck.all_steps()
    ck.close()
    assert len(saved) == 1 and 8 <= saved[0] <= 11, saved  # no periodic save before step 100
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    # the steps after the log step 5 up to the saved one keep a row
    assert saved[0] % 5 and [r["step"] for r in rows if r["split"] == "train"] == [5, saved[0]]

    # Evaluating the stopped run says how to calibrate it at its step, and that command does it.
    from transpose_jax import run_files

    with caplog.at_level(logging.WARNING, logger="transpose_jax.run_files"):
        run_files.load_run(config, workdir)
    assert f"--config.train.steps={saved[0]}" in caplog.text, caplog.text
    at_stop = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, *extra,
                          f"train.steps={saved[0]}"))  # fmt: skip
    rows_before = (workdir / "metrics.jsonl").read_text()
    config_before = (workdir / "config.json").read_text()
    train_lib.build_task(at_stop)  # bin/train's task: its schedule builds, the warmup unfinished
    result = train_lib.train(at_stop, workdir, task=task, datasets=boxes_data())
    assert result["status"] == "done" and result["step"] == saved[0]
    assert json.loads((workdir / "calibration.json").read_text())["objects"] > 0
    assert (workdir / "metrics.jsonl").read_text() == rows_before  # no step trained
    # nor did it rewrite config.json: the steps on disk trained with train.steps=20's schedule
    # (a resume that trains nothing used to leave its own config there, which bin/evaluate,
    # bin/predict and init_* then read as the run's)
    assert (workdir / "config.json").read_text() == config_before
    (workdir / "calibration.json").unlink()

    # Validation reads each val image at steps 10 and 20; the third read is the calibration's.
    val = BrokenDataset(index=0, on_read=3, n=4, seed=1)
    with pytest.raises(OSError, match="boxes/000000: unreadable"):
        train_lib.train(config, workdir, task=task, datasets=boxes_data(val=val))
    assert not (workdir / "calibration.json").exists()
    ck = Checkpointer(workdir / "checkpoints", keep=3)
    assert ck.latest_step() == 20
    ck.close()
    rows_before = (workdir / "metrics.jsonl").read_text()
    result = train_lib.train(config, workdir, task=task, datasets=boxes_data())
    assert result["status"] == "done" and result["step"] == 20
    assert json.loads((workdir / "calibration.json").read_text())["objects"] > 0
    assert (workdir / "metrics.jsonl").read_text() == rows_before  # no step trained again


def test_a_failed_background_save_stops_the_run_at_the_next_log_step(tiny, tmp_path, monkeypatch):
    """The save of step 10 fails in orbax's thread (a full disk; here a meta JSON cannot write):
    the run stops at the log step after it with the step and the newest complete checkpoint
    named, trying no further save, instead of training on to the next save (or the end)."""
    from transpose_jax.checkpoint import CheckpointSaveError

    config, task = tiny
    real = train_lib.Checkpointer.save

    def save(self, step, state, meta):
        real(self, step, state, {**meta, "broken": object()} if step == 10 else meta)

    monkeypatch.setattr(train_lib.Checkpointer, "save", save)
    message = (
        r"the save of step 10 failed \(TypeError: .*\); the newest complete checkpoint is step 5"
    )
    with pytest.raises(CheckpointSaveError, match=message):
        train_lib.train(config, tmp_path / "run", task=task, datasets=boxes_data())
    ck = Checkpointer(tmp_path / "run" / "checkpoints", keep=3)
    assert ck.all_steps() == [5]
    ck.close()
    rows = [json.loads(ln) for ln in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert max(r["step"] for r in rows) <= 15  # not trained on to step 20
    monkeypatch.setattr(train_lib, "train", lambda *a, **k: (_ for _ in ()).throw(
        CheckpointSaveError("ck: the save of step 10 failed")))  # fmt: skip
    assert train_lib.main(["--config", str(REPO / "configs" / "tiny.py"),
                           "--workdir", str(tmp_path / "x")]) == 1  # fmt: skip


def test_a_workdir_takes_one_training_process_at_a_time(tiny, tmp_path):
    """A second bin/train on a run folder cleaned up the first's save in flight (orbax removes
    unfinished saves when it starts) and wrote over its metrics.jsonl; the first then died on
    orbax's FileNotFoundError, printed as a usage error."""
    config, task = tiny
    (tmp_path / "run").mkdir()
    held = run_folder.lock_workdir(tmp_path / "run")
    message = rf"--workdir {tmp_path / 'run'}: another bin/train \(pid {os.getpid()}\) is training"
    with pytest.raises(train_lib.config_lib.ConfigError, match=message):
        run_folder.lock_workdir(tmp_path / "run")
    with pytest.raises(train_lib.config_lib.ConfigError, match=message):
        train_lib.train(config, tmp_path / "run", task=task, datasets=boxes_data())
    assert not (tmp_path / "run" / "config.json").exists()
    held.close()
    run_folder.lock_workdir(tmp_path / "run").close()  # free again


def test_a_tensorboard_flag_without_a_writer_is_refused_before_the_run_folder(
    tiny, tmp_path, monkeypatch
):
    config, task = tiny
    for module in ("tensorboardX", "torch", "torch.utils.tensorboard"):
        monkeypatch.setitem(sys.modules, module, None)  # importing it raises ImportError
    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "train.tensorboard=True"))
    with pytest.raises(train_lib.config_lib.ConfigError, match=r"train\.tensorboard=True needs"):
        train_lib.train(config, tmp_path / "run", task=task, datasets=boxes_data())
    assert not (tmp_path / "run").exists()


def test_a_failed_transfer_saves_the_data_position_of_the_saved_step(tiny, tmp_path, monkeypatch):
    """The batch of step 7 fails on its way to the device (an out-of-memory transfer, say): the
    state saved is step 6's, with the position after step 6's batch, so the rerun trains step 7
    on that same batch. The position used to be taken when saving, one batch past the state."""
    config, task = tiny
    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "train.checkpoint_every=100"))
    real, calls = train_lib.device_batch, []

    def device_batch(batch, mesh):
        calls.append(1)
        if len(calls) == 7:
            raise RuntimeError("RESOURCE_EXHAUSTED: out of memory while copying the batch")
        return real(batch, mesh)

    monkeypatch.setattr(train_lib, "device_batch", device_batch)
    with pytest.raises(RuntimeError, match="RESOURCE_EXHAUSTED"):
        train_lib.train(config, tmp_path / "run", task=task, datasets=boxes_data())
    _, meta = _final_state(tmp_path / "run", task, 6)
    # 8 records in batches of 2: steps 1-4 read epoch 0, steps 5 and 6 batches 0 and 1 of epoch 1
    assert (meta["data"]["epoch"], meta["data"]["batch"]) == (1, 2)


def test_own_loss_term_joins_training_by_name(tiny):
    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "loss.weights.centre=2.0"))
    with pytest.raises(train_lib.config_lib.ConfigError, match="no loss term named centre"):
        train_lib.build_task(config)

    def centre_term(outputs, targets, indices, models):
        pred = losses.gather_matched(outputs["boxes"], indices)
        err = jnp.abs(pred[..., :2] - targets["boxes"][..., :2]).sum(-1)
        return losses.TermValues(err, losses.matched_mask(targets, indices))

    task = train_lib.build_task(config, terms={"centre": centre_term})
    mesh = train_lib.make_mesh()
    ds = BoxesDataset(n=2)
    with pipeline.build_loader(ds, config.data.to_dict(), train=False) as loader:
        batch = train_lib.device_batch(next(iter(loader)), mesh)
    models = train_lib.device_models(pipeline.model_arrays(ds.models, 64, 0), mesh)
    state = train_lib.abstract_state(task, mesh)  # traced, not compiled
    _, metrics, _ = jax.eval_shape(
        lambda p, s: train_lib.forward_losses(
            task, p, s, batch, models, jax.random.key(0), train=False
        ),
        state.params, state.batch_stats,
    )  # fmt: skip
    assert {"centre", "centre_weighted", "centre_aux_0"} <= set(metrics), sorted(metrics)


def test_the_coords_term_reads_the_object_map_of_the_batch():
    """loss.weights.coords with the RoI head's coordinates and data.object_map: the loader's
    obj_map reaches the term through the device batch, for the final and auxiliary layers."""
    coords = ("loss.weights.coords=1.0", "model.rotation_input=roi", "model.roi_coords=True",
              "data.object_map=True")  # fmt: skip
    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, *coords))
    task = train_lib.build_task(config)
    mesh = train_lib.make_mesh()
    ds = BoxesDataset(n=2)
    with pipeline.build_loader(ds, config.data.to_dict(), train=False) as loader:
        host = next(iter(loader))
    assert host["obj_map"].shape == (2, 64, 64) and (host["obj_map"] >= 0).any()
    batch = train_lib.device_batch(host, mesh)
    models = train_lib.device_models(pipeline.model_arrays(ds.models, 64, 0), mesh)
    state = train_lib.abstract_state(task, mesh)  # traced, not compiled
    _, metrics, _ = jax.eval_shape(
        lambda p, s: train_lib.forward_losses(
            task, p, s, batch, models, jax.random.key(0), train=False
        ),
        state.params, state.batch_stats,
    )  # fmt: skip
    assert {"coords", "coords_weighted", "coords_aux_0"} <= set(metrics), sorted(metrics)


def test_the_detector_of_a_both_run_starts_and_drops_out_as_a_detector_run():
    """Stage ``both`` vs stage ``detector``, same seed: the detector's initial parameters and,
    with dropout, its training loss at the same params and step key are the same, as the module
    doc promises ("the same updates it would get alone"). Its key used to be folded with its
    index among the stage's networks (1 after ``depth``, 0 alone): other weights, other masks."""
    mesh = train_lib.make_mesh()
    ds = BoxesDataset(n=2)
    models = train_lib.device_models(pipeline.model_arrays(ds.models, 64, 0), mesh)
    states, losses_at_both_params = {}, {}
    for stage in ("both", "detector"):
        config = load_config(REPO / "configs" / "tiny.py",
                             (*OVERRIDES, f"train.stage={stage}", "model.dropout=0.5"))  # fmt: skip
        task = train_lib.build_task(config)
        states[stage] = train_lib.init_state(task, mesh)
        with pipeline.build_loader(ds, config.data.to_dict(), train=False) as loader:
            batch = train_lib.device_batch(next(iter(loader)), mesh)
        names = tuple(task.modules)
        state = states["both"]
        params = {n: state.params[n] for n in names}
        stats = {n: state.batch_stats[n] for n in names}
        detection = jax.jit(
            lambda p, s, task=task, batch=batch: train_lib.forward_losses(
                task, p, s, batch, models, jax.random.key(7), train=True
            )[1]["detection"]
        )
        losses_at_both_params[stage] = float(detection(params, stats))
    both, alone = (jax.tree.leaves(states[s].params["detector"]) for s in ("both", "detector"))
    for a, b in zip(both, alone, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert losses_at_both_params["both"] == losses_at_both_params["detector"], losses_at_both_params


def test_a_run_with_its_own_loss_term_loads_for_inference(tiny, tmp_path):
    """Inference computes no loss: a run whose saved config weighs a term of the user's own loads
    without it. A config of other networks is refused naming the checkpoint and the fix; a
    wrong workdir is refused before anything is written."""
    from transpose_jax import run_files
    from transpose_jax.checkpoint import CheckpointMismatch
    from transpose_jax.config import load_run_config

    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "loss.weights.centre=2.0"))
    workdir = tmp_path / "run"
    workdir.mkdir()
    (workdir / "config.json").write_text(config.to_json_best_effort())
    _, task = tiny
    ckpt = Checkpointer(workdir / "checkpoints", keep=1, async_save=False)
    ckpt.save(0, train_lib.init_state(task, train_lib.make_mesh()), {})
    ckpt.close()
    saved = load_run_config(workdir)
    assert saved.loss.weights.centre == 2.0
    variables, restored = run_files.load_run(saved, workdir)
    assert {"detector", "depth", "w1", "depth_offset"} <= set(variables)
    assert restored == run_files.RestoredCheckpoint(step=0, parameters="own")

    other = load_config(REPO / "configs" / "tiny.py", ("model.d_model=16",))
    with pytest.raises(CheckpointMismatch, match=r"step 0: the saved state does not fit") as info:
        run_files.load_run(other, workdir)
    assert "leave out --config" in str(info.value) and str(workdir) in str(info.value)
    shallower = load_config(REPO / "configs" / "tiny.py", ("model.num_decoder_layers=1",))
    with pytest.raises(CheckpointMismatch, match=r"decoder.*: saved, not in these networks"):
        run_files.load_run(shallower, workdir)
    with pytest.raises(FileNotFoundError, match="is --workdir a training run"):
        run_files.load_run(saved, tmp_path / "typo")
    assert not (tmp_path / "typo").exists()


def test_ctrl_c_before_the_loop_exits_130_without_a_traceback(tmp_path, monkeypatch, capfd):
    """Ctrl-C while the steps compile (before the loop watches for it) printed a
    KeyboardInterrupt traceback and exited -2."""

    def compiling(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_lib, "train", compiling)
    argv = ["--config", str(REPO / "configs" / "tiny.py"), "--workdir", str(tmp_path / "run")]
    assert train_lib.main(argv) == train_lib.EXIT_INTERRUPTED == 130
    err = capfd.readouterr().err
    assert f"interrupted before a step could be saved: {tmp_path / 'run'}/checkpoints" in err
    assert "Traceback" not in err


def test_sigterm_requests_a_save_like_ctrl_c(caplog):
    previous = signal.getsignal(signal.SIGTERM)
    with train_lib._Interrupt(train_lib.make_mesh(), 6) as interrupt:
        assert not interrupt.agreed(7)
        os.kill(os.getpid(), signal.SIGTERM)
        assert interrupt.requested and interrupt.agreed(8)
    assert signal.getsignal(signal.SIGTERM) is previous
    assert "SIGTERM during step 8: saving a checkpoint and stopping" in caplog.text


def test_a_hangup_saves_unless_nohup_ignores_it():
    """A run in the foreground of an ssh session that drops got SIGHUP and died unsaved: it now
    saves like SIGTERM; under nohup (SIGHUP ignored) it goes on, as nohup promises."""
    previous = signal.signal(signal.SIGHUP, signal.SIG_DFL)
    try:
        with train_lib._Interrupt(train_lib.make_mesh(), 0) as interrupt:
            os.kill(os.getpid(), signal.SIGHUP)
            assert interrupt.requested
        assert signal.getsignal(signal.SIGHUP) == signal.SIG_DFL  # restored on leaving
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
        with train_lib._Interrupt(train_lib.make_mesh(), 0) as interrupt:
            assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN  # left to nohup
            os.kill(os.getpid(), signal.SIGHUP)
            assert not interrupt.requested
    finally:
        signal.signal(signal.SIGHUP, previous)


@pytest.mark.parametrize("key, value", [("log_every", 0), ("checkpoint_every", 0),
                                        ("plot_every", -1), ("eval_every", -1)])  # fmt: skip
def test_bad_intervals_name_the_key(tiny, tmp_path, key, value):
    """Refused when the config loads (train() checks them too, for a config built otherwise)."""
    with pytest.raises(train_lib.config_lib.ConfigError, match=f"config.train.{key}={value}"):
        load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, f"train.{key}={value}"))
    config = load_config(REPO / "configs" / "tiny.py", OVERRIDES).copy_and_resolve_references()
    config.train[key] = value  # past the load's checks
    with pytest.raises(train_lib.config_lib.ConfigError, match=f"config.train.{key}={value}"):
        train_lib.train(config, tmp_path / "run", task=tiny[1], datasets=boxes_data())
    assert not (tmp_path / "run").exists()


def test_a_step_drop_inside_the_warmup_is_refused_before_the_run_folder(tiny, tmp_path):
    overrides = ("optimizer.schedule=step", "optimizer.warmup_steps=10", "optimizer.decay_at=0.5")
    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, *overrides))
    with pytest.raises(train_lib.config_lib.ConfigError, match=r"decay_at=0.5 of config\.train"):
        train_lib.train(config, tmp_path / "run", task=tiny[1], datasets=boxes_data())
    assert not (tmp_path / "run").exists()


def test_weights_for_a_network_the_stage_does_not_train_are_refused(tmp_path):
    overrides = (*OVERRIDES, "train.stage=detector", "train.init_depth=weights/resnet18")
    config = load_config(REPO / "configs" / "tiny.py", overrides)
    message = "train.init_depth='weights/resnet18': config.train.stage='detector' trains no depth"
    with pytest.raises(train_lib.config_lib.ConfigError, match=re.escape(message)):
        train_lib.train(config, tmp_path / "run", datasets=boxes_data())
    assert not (tmp_path / "run").exists()


def test_networks_of_two_runs_assemble_into_one_calibrated_run(tiny, tmp_path):
    """``train.steps=0`` with ``init_detector`` / ``init_depth`` naming a detector run and a
    depth run, as the README joins them: each network with its parameters and frozen statistics,
    saved at step 0 with the refinement calibrated; ``run_files.load_run`` reads the result, and
    the same command again finds it done. Assembling other runs into it is refused."""
    from transpose_jax import run_files

    _, task = tiny
    det, det_state = stage_run(tmp_path / "det", "detector", 0.01)
    dep, dep_state = stage_run(tmp_path / "dep", "depth", -0.02)
    assemble = (*OVERRIDES, "train.steps=0", f"train.init_detector={det}",
                f"train.init_depth={dep}")  # fmt: skip
    config0 = load_config(REPO / "configs" / "tiny.py", assemble)
    result = train_lib.train(config0, tmp_path / "ab", task=task, datasets=boxes_data())
    assert result["status"] == "done" and result["step"] == 0
    calibration = json.loads((tmp_path / "ab" / "calibration.json").read_text())
    assert calibration["objects"] > 0 and calibration["step"] == 0
    assert run_files.load_model_info(tmp_path / "ab", 5)["names"] == BoxesDataset().class_names
    loaded, restored = run_files.load_run(config0, tmp_path / "ab")
    assert restored.step == 0
    for network, want in (("detector", det_state), ("depth", dep_state)):
        for got, ref in ((loaded[network]["params"], want.params[network]),
                         (loaded[network]["batch_stats"], want.batch_stats[network])):  # fmt: skip
            for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_allclose(np.asarray(loaded["w1"]), calibration["w1"], rtol=1e-6)
    # Running the command again finds the run done: nothing trained, nothing calibrated again.
    before = (tmp_path / "ab" / "calibration.json").stat().st_mtime_ns
    assert train_lib.train(config0, tmp_path / "ab", task=task, datasets=boxes_data())["step"] == 0
    assert (tmp_path / "ab" / "calibration.json").stat().st_mtime_ns == before
    other = load_config(REPO / "configs" / "tiny.py", (*assemble[:-1], f"train.init_depth={det}"))
    with pytest.raises(
        train_lib.config_lib.ConfigError,
        match=r"already holds networks assembled from config.train.init_depth=",
    ):
        train_lib.train(other, tmp_path / "ab", task=task, datasets=boxes_data())
    # A run's own folder as its init is refused before anything is written.
    own = load_config(REPO / "configs" / "tiny.py",
                      (*OVERRIDES, f"train.init_depth={tmp_path / 'new'}"))  # fmt: skip
    with pytest.raises(train_lib.config_lib.ConfigError, match=r"is this run's own --workdir"):
        train_lib.train(own, tmp_path / "new", task=task, datasets=boxes_data())
    assert not (tmp_path / "new").exists()


def test_the_calibration_file_records_the_step_it_was_fitted_at(tmp_path, monkeypatch):
    """calibration.json holds the step of the networks it was fitted on, which
    ``run_files.load_run`` compares with the step it restores (a run trained on past its
    calibration and stopped keeps the older file), and the window its depth offsets were
    measured with, which it must match."""
    from transpose_jax import validation

    fitted = {"fusion": "translation", "w1": 0.4, "depth_offset": 0.01, "objects": 3}
    monkeypatch.setattr(validation, "val_batches", lambda *a, **k: iter(()))
    monkeypatch.setattr(validation, "calibrate_refinement", lambda *a, **k: dict(fitted))
    state = train_lib.TrainState(params={}, batch_stats={}, opt_state=(),
                                 step=jnp.int32(30), rng=jnp.zeros(2, jnp.uint32))  # fmt: skip
    config = load_config(REPO / "configs" / "tiny.py", OVERRIDES)
    path = tmp_path / "calibration.json"
    train_lib._write_calibration(config, None, state, None, {}, None, path)
    assert json.loads(path.read_text()) == {**fitted, "step": 30, "window": config.refine.window}


def test_frozen_parameters_of_a_network_from_scratch_are_named(tiny, tmp_path, caplog):
    """The default frozen_patterns (DETR's stem and layer1, meant for ImageNet weights) on a
    network without ``train.init_*`` of a fresh run: a warning says that those tensors stay
    random and how to train them; a network with weights, or no frozen pattern, is left alone."""
    _, task = tiny
    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "train.calibrate_bn=false",
                         "train.init_detector=runs/det"))  # fmt: skip
    ckpt = Checkpointer(tmp_path / "checkpoints", keep=1)
    state = object()  # a fresh run's state, loaded before; not read without calibrate_bn
    with caplog.at_level(logging.WARNING, logger="transpose_jax.train"):
        start, same = train_lib._start_or_resume(
            config, task, train_lib.make_mesh(), ckpt, None, None, state, {}, None
        )
    ckpt.close()
    assert (start, same) == (0, state)
    assert len(caplog.records) == 1, caplog.text
    message = caplog.records[0].getMessage()
    assert (
        "freezes 5 parameter tensors of the depth network (depth/backbone/conv1/kernel" in message
    )
    assert "config.train.init_depth is empty" in message
    assert "--config.optimizer.frozen_patterns='()'" in message
    caplog.clear()
    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "optimizer.frozen_patterns=()"))
    unfrozen = train_lib.build_task(config)
    with caplog.at_level(logging.WARNING, logger="transpose_jax.train"):
        train_lib._warn_frozen_at_random(task.labels, [])  # both networks pretrained
        train_lib._warn_frozen_at_random(unfrozen.labels, ["detector", "depth"])
    assert not caplog.records, caplog.text


def test_zero_steps_need_every_network_given(tmp_path):
    overrides = (*OVERRIDES, "train.steps=0", "train.init_detector=runs/detector")
    config = load_config(REPO / "configs" / "tiny.py", overrides)
    message = "config.train.steps=0 trains nothing: it assembles the networks of"
    with pytest.raises(train_lib.config_lib.ConfigError, match=message) as info:
        train_lib.train(config, tmp_path / "run", datasets=boxes_data())
    assert "config.train.init_depth is empty" in str(info.value)
    assert not (tmp_path / "run").exists()


def test_bin_train_refuses_a_bad_config_in_one_line(tmp_path):
    """A config error found after the flags parse (here the stage; the same path carries dataset
    and checkpoint errors) ends bin/train with status 2 and one line, not a traceback."""
    out = subprocess.run(
        [sys.executable, str(REPO / "bin" / "train"), "--config", str(REPO / "configs" / "tiny.py"),
         "--workdir", str(tmp_path / "run"), "--config.train.stage=detectr"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    assert "bin/train: error: config.train.stage='detectr': expected one of" in out.stderr
    assert not (tmp_path / "run").exists()


def test_a_data_error_mid_run_is_one_line_naming_the_image(tmp_path, monkeypatch, capsys):
    """A dataset error inside the loop (data.overflow='error' at an image with too many objects,
    hours in) ended bin/train with a traceback, and the one-line form dropped the loader's note
    naming the record; it is one line with the note, status 2."""
    from transpose_jax.data.io import DatasetError

    def fail(*args, **kwargs):
        error = DatasetError("scene/000007: 9 objects exceed max_objects=8")
        error.add_note("loader: while preparing dataset record 7 (id 'scene/000007'), epoch 3")
        raise error

    monkeypatch.setattr(train_lib, "train", fail)
    with pytest.raises(SystemExit) as info:
        train_lib.main(["--config", str(REPO / "configs" / "tiny.py"), "--workdir",
                        str(tmp_path / "run")])  # fmt: skip
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == (
        "bin/train: error: scene/000007: 9 objects exceed max_objects=8; loader: while preparing "
        "dataset record 7 (id 'scene/000007'), epoch 3"
    )
    assert "Traceback" not in err


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--num-processes", "0"], "--num-processes 0: must be ≥ 1"),
        (["--num-processes", "2", "--process-id", "2"], "--process-id 2: must lie in 0..N-1"),
        (["--process-id", "-1"], "--process-id -1: must lie in 0..N-1"),
    ],
)
def test_bad_multi_host_flags_are_one_line(tmp_path, capsys, flags, message):
    """They reached jax.distributed.initialize, whose ValueError was a traceback."""
    argv = ["--config", str(REPO / "configs" / "tiny.py"), "--workdir", str(tmp_path / "run")]
    with pytest.raises(SystemExit) as e:
        train_lib.main([*argv, *flags])
    assert e.value.code == 2
    assert message in capsys.readouterr().err.strip().splitlines()[-1]
    assert not (tmp_path / "run").exists()


def test_a_partial_set_of_multi_host_flags_is_one_line(tmp_path):
    """jax.distributed.initialize's ValueError (two processes, no coordinator) was a traceback.
    In a fresh process: one that has used JAX cannot initialise it (a RuntimeError first)."""
    out = subprocess.run(
        [sys.executable, str(REPO / "bin" / "train"), "--config", str(REPO / "configs" / "tiny.py"),
         "--workdir", str(tmp_path / "run"), "--num-processes", "2", "--process-id", "0"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    assert ("bin/train: error: --num-processes, --process-id: jax.distributed.initialize "
            "refused them (coordinator_address should be defined") in out.stderr  # fmt: skip
    assert "give all three of --coordinator-address (or JAX_COORDINATOR_ADDRESS)" in out.stderr
    assert not (tmp_path / "run").exists()


def test_class_count_and_object_count_against_the_model(tiny, tmp_path):
    config, task = tiny

    class ThreeClasses(BoxesDataset):
        num_classes = 3

    with pytest.raises(train_lib.config_lib.ConfigError,
                       match=r"'train'.* 3 classes .*config.model.num_classes=5"):  # fmt: skip
        train_lib.train(config, tmp_path / "a", task=task, datasets=boxes_data(ThreeClasses()))
    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "data.max_objects=7"))
    message = r"config.data.max_objects=7 exceeds config.model.num_queries=6"
    with pytest.raises(train_lib.config_lib.ConfigError, match=message):
        train_lib.train(config, tmp_path / "b", task=task, datasets=boxes_data())


@pytest.mark.parametrize("split", ["train", "val"])
def test_a_split_without_a_target_object_is_refused(tiny, tmp_path, split):
    """A split whose every object is filtered out (data.obj_ids, data.min_visib_fract) would
    train the detector to find nothing: refused before the run folder is made."""
    config, task = tiny

    class NoTargets(BoxesDataset):
        def target_counts(self) -> np.ndarray:  # as BOPDataset counts them from its annotations
            return np.zeros(self.num_classes, np.int64)

    index = ["train", "val"].index(split)
    message = (
        rf"the {split} split \(config.data.splits\[{index}\]=.*\) has 8 images but no target "
        r"object: .*config.data.obj_ids=None .*config.data.min_visib_fract=0.0"
    )
    datasets = {**boxes_data(), split: NoTargets()}
    with pytest.raises(train_lib.config_lib.ConfigError, match=message):
        train_lib.train(config, tmp_path / "run", task=task, datasets=datasets)
    assert not (tmp_path / "run").exists()


def test_a_depth_network_without_depth_is_refused(tmp_path):
    """An RGB-only training split (BOP scenes without depth/) gave the depth network no pixel to
    learn from; a detector trains on it."""

    class RGBOnly(BoxesDataset):
        has_depth = False  # as BOPDataset says of a split none of whose scenes has depth/

    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "train.stage=both"))
    with pytest.raises(train_lib.config_lib.ConfigError,
                       match=r"has no depth/ folder in any scene: the depth network of "
                       r"config.train.stage='both' would learn from no pixel"):  # fmt: skip
        train_lib.train(config, tmp_path / "run", datasets={**boxes_data(), "train": RGBOnly()})
    assert not (tmp_path / "run").exists()


def test_depth_beyond_the_networks_bound_is_refused(tmp_path):
    """Ground truth that lies beyond config.depth.max_depth everywhere (depth in millimetres
    read as metres) is left out of the loss pixel by pixel: the depth network would learn from
    nothing, so the run is refused on its first batch, before any step (no checkpoint)."""

    class Millimetres(BoxesDataset):
        def __getitem__(self, i: int) -> dict:
            record = super().__getitem__(i)
            return {**record, "depth": record["depth"] * 1000.0}

    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "train.stage=both"))
    with pytest.raises(train_lib.config_lib.ConfigError,
                       match=r"split 'train': 100\.0 % of the valid ground-truth depth pixels .*"
                       r"config.depth.max_depth=2.0 m: the depth network would learn from no "
                       r"pixel"):  # fmt: skip
        train_lib.train(config, tmp_path / "run", datasets={**boxes_data(), "train": Millimetres()})
    assert not (tmp_path / "run" / "checkpoints").exists() or not any(
        (tmp_path / "run" / "checkpoints").iterdir()
    )


def test_an_unreadable_test_split_is_refused_before_training(tmp_path, caplog):
    """bin/evaluate scores data.splits[2]; a missing folder (or list, or data.image_ids file)
    there stopped the evaluation only after the whole training run."""
    config = load_config(REPO / "configs" / "tiny.py",
                         (*OVERRIDES, f"data.root={tmp_path / 'data'}", "data.num_images=(4, 2, 2)",
                          "data.splits=('train', 'val', 'tset')"))  # fmt: skip
    with pytest.raises(train_lib.config_lib.ConfigError,
                       match=r"the test split \(config.data.splits\[2\]='tset'\), which "
                       r"bin/evaluate scores, cannot be read: .*tset"):  # fmt: skip
        train_lib.train(config, tmp_path / "run")
    assert not (tmp_path / "run").exists()
    data = {**config.data.to_dict(), "splits": ("train", "val", "test")}
    train_data.check_test_split(data, 0.0)  # the generated test split reads
    (tmp_path / "data" / "empty").mkdir()  # a split folder without images
    with caplog.at_level(logging.WARNING, logger="transpose_jax.train_data"):
        train_data.check_test_split({**data, "splits": ("train", "val", "empty")}, 0.0)
    assert "splits[2]='empty'), which bin/evaluate scores by default, has no images" in caplog.text
    # read as bin/evaluate reads it: a targets file beside a training filter data.min_visib_fract
    # that would drop listed targets is fine (evaluate scores with eval.min_visib_fract)
    import json

    entries = [dict(scene_id=int(f.parent.name), im_id=int(im), obj_id=o["obj_id"])
               for f in sorted((tmp_path / "data" / "test").glob("*/scene_gt.json"))
               for im, objects in json.loads(f.read_text()).items() for o in objects]  # fmt: skip
    (tmp_path / "targets.json").write_text(json.dumps(entries))
    listed = {**data, "image_ids": str(tmp_path / "targets.json"), "min_visib_fract": 0.999}
    train_data.check_test_split(listed, 0.0)
    with pytest.raises(train_lib.config_lib.ConfigError, match=r"min_visib_fract=0\.999"):
        train_data.check_test_split(listed, 0.999)  # what evaluate would refuse


@pytest.mark.parametrize("split", ["train", "val"])
def test_a_split_smaller_than_a_batch_is_refused(tiny, tmp_path, split):
    config, task = tiny
    small = BoxesDataset(n=1, seed=1)
    index = ["train", "val"].index(split)
    message = rf"config.data.splits\[{index}\].* 1 images.*batch_size=2"
    with pytest.raises(train_lib.config_lib.ConfigError, match=message):
        datasets = {**boxes_data(), split: small}
        train_lib.train(config, tmp_path / "run", task=task, datasets=datasets)
    assert not (tmp_path / "run").exists()


def test_resuming_with_other_data_settings_names_them(tiny, tmp_path):
    """A checkpoint whose loader read 4-image batches, resumed with batch_size 2: one message
    naming the run and the settings, not the loader's internal state. The refused resume leaves
    the run's models.json (its class names) as it was, not the other data's."""
    from transpose_jax import run_files

    config, task = tiny
    state = train_lib.init_state(task, train_lib.make_mesh())
    state = state.replace(step=jnp.asarray(3, state.step.dtype))  # as a save at step 3 holds
    with pipeline.build_loader(BoxesDataset(), config.data.to_dict(), train=True,
                               batch_size=4) as loader:  # fmt: skip
        saved = loader.state()
    ckpt = Checkpointer(tmp_path / "run" / "checkpoints", keep=1, async_save=False)
    ckpt.save(3, state, {"step": 3, "data": saved, "config": {}})
    names = ["apple", "banana", "cherry", "date", "elder"]
    run_files.save_model_info(tmp_path / "run", {**BoxesDataset().models, "names": names})
    message = r"cannot resume .*run/checkpoints: .*batch_size=4.*config.data.batch_size"
    with pytest.raises(train_lib.config_lib.ConfigError, match=message):
        train_lib.train(config, tmp_path / "run", task=task, datasets=boxes_data())
    assert run_files.load_model_info(tmp_path / "run")["names"] == names


def test_nan_pixel_reaches_the_step_metrics(tiny):
    """A NaN in the image shows in the loss and the gradients the guard reads (the pipeline casts
    record images to uint8, so this one is injected into the device batch). ``pose`` stays
    finite: its safe norms map a NaN prediction to 0."""
    config, task = tiny
    mesh = train_lib.make_mesh()
    ds = BoxesDataset()
    models = train_lib.device_models(pipeline.model_arrays(ds.models, 64, 0), mesh)
    with pipeline.build_loader(ds, config.data.to_dict(), train=True) as loader:
        host = next(iter(loader))
    host["image"][1, 10, 10, 0] = np.nan
    state = train_lib.init_state(task, mesh)
    step = train_lib.make_train_step(config, task=task, mesh=mesh)
    _, metrics = step(state, train_lib.device_batch(host, mesh), models)
    bad = {k for k, v in jax.device_get(metrics).items() if not np.isfinite(v)}
    assert {"loss", "detection", "class", "patch", "depth", "grad_norm"} <= bad


def _one_step(config, task, mesh):
    """Loss and parameters after one step from the initial state on the first batch, and the
    depth network's batch-norm statistics calibrated on that batch (sharded as the step's)."""
    ds = BoxesDataset()
    with pipeline.build_loader(ds, config.data.to_dict(), train=True) as loader:
        host = next(iter(loader))
    batch = train_lib.device_batch(host, mesh)
    models = train_lib.device_models(pipeline.model_arrays(ds.models, 64, 0), mesh)
    state = train_lib.init_state(task, mesh)
    stats = train_lib.calibrate_batch_stats(task, state, host, ["depth"], mesh).batch_stats
    state, metrics = train_lib.make_train_step(config, task=task, mesh=mesh)(state, batch, models)
    shards = len({str(s.index) for s in batch["image"].addressable_shards})
    leaves = [np.asarray(x) for x in (*jax.tree.leaves(state.params),
                                      *jax.tree.leaves(stats["depth"]))]  # fmt: skip
    return float(metrics["loss"]), leaves, shards


TWO_DEVICES = textwrap.dedent(
    """
    import sys
    import jax, numpy as np
    sys.path.insert(0, sys.argv[1])
    from test_train import OVERRIDES, REPO, _one_step
    from transpose_jax import train
    from transpose_jax.config import load_config

    assert jax.device_count() == 2, jax.devices()
    config = load_config(REPO / "configs" / "tiny.py", OVERRIDES)
    loss, params, shards = _one_step(config, train.build_task(config), train.make_mesh())
    np.savez(sys.argv[2], loss=loss, shards=shards, *params)
    """
)


@pytest.mark.slow
def test_two_devices_match_one(tiny, two_devices):
    """Batch sharded over 2 (forced host) devices: same loss and updated params as 1 device,
    and the same batch-norm calibration (each device runs its rows; it ran the whole batch)."""
    config, task = tiny
    proc, out = two_devices
    loss1, params1, shards1 = _one_step(config, task, train_lib.make_mesh())
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr[-3000:]
    two = np.load(out)
    assert shards1 == 1 and int(two["shards"]) == 2
    params2 = [two[f"arr_{i}"] for i in range(len(params1))]
    diffs = [float(np.max(np.abs(a - b))) for a, b in zip(params1, params2, strict=True)]
    report = (
        f"loss {loss1!r} vs {float(two['loss'])!r}, largest param differences {sorted(diffs)[-3:]}"
    )
    assert abs(float(two["loss"]) - loss1) <= 1e-5 * max(1.0, abs(loss1)), report
    assert max(diffs) <= 1e-5, report


def test_cli_help_lists_flags():
    proc = subprocess.run([sys.executable, str(REPO / "bin" / "train"), "--help"],
                          capture_output=True, text=True, timeout=60, cwd=REPO)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    for flag in ("--config", "--workdir", "--verbosity", "--distributed", "--coordinator-address"):
        assert flag in proc.stdout


def test_converted_weights_of_another_shape_are_refused_before_the_run_folder(tiny, tmp_path):
    """A ResNet-18 of width 64 into tiny's width-8 depth network: ``train`` raises a ConfigError
    naming the flag, the tensor, both shapes and what to change, before the run folder is made
    (test_pretrained has the other refusals)."""
    from transpose_jax import convert

    _, task = tiny
    error = train_lib.config_lib.ConfigError
    wide = {"params": {"conv1": {"kernel": np.zeros((7, 7, 3, 64), np.float32)}}}
    resnet = {"model": "ResNet", "kwargs": {"depth": 18, "width": 64, "dilation": False}}
    convert.save_variables(tmp_path / "r18", wide, resnet)
    run = load_config(REPO / "configs" / "tiny.py",
                      (*OVERRIDES, f"train.init_depth={tmp_path / 'r18'}"))  # fmt: skip
    with pytest.raises(error) as info:
        train_lib.train(run, tmp_path / "run", task=task, datasets=boxes_data())
    message = str(info.value)
    assert message.startswith(f"config.train.init_depth='{tmp_path / 'r18'}': "), message
    assert "params/backbone/conv1/kernel is (7, 7, 3, 64) in those weights, (7, 7, 3, 8)" in message
    assert "config.depth.backbone_width=8: set --config.depth.backbone_width=64" in message
    assert not (tmp_path / "run").exists()  # no checkpoints/ or models.json left behind


def test_resuming_past_a_damaged_newest_checkpoint(tiny, tmp_path, caplog):
    """The newest step's files damaged (zeroed): the rerun warns naming that step's folder,
    resumes from the older intact step, trains on and saves the damaged step again."""
    config, task = tiny
    extra = ("train.steps=10", "train.eval_every=0", "train.calibrate_bn=false")
    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, *extra))
    workdir = tmp_path / "run"
    assert train_lib.train(config, workdir, task=task, datasets=boxes_data())["step"] == 10
    for p in (workdir / "checkpoints" / "10" / "state").rglob("*"):
        if p.is_file() and p.parent.name == "d":
            p.write_bytes(b"\0" * p.stat().st_size)
    (workdir / "calibration.json").unlink()
    with caplog.at_level(logging.WARNING, logger="transpose_jax.checkpoint"):
        result = train_lib.train(config, workdir, task=task, datasets=boxes_data())
    assert result["status"] == "done" and result["step"] == 10
    damaged = workdir / "checkpoints" / "10"
    assert f"{damaged}: checkpoint step 10 cannot be read" in caplog.text, caplog.text
    assert "resuming from step 5 instead" in caplog.text
    assert (workdir / "checkpoints" / "10.damaged").is_dir()
    ck = Checkpointer(workdir / "checkpoints", keep=3)
    assert ck.all_steps() == [5, 10]
    state, meta = ck.restore(train_lib.abstract_state(task, train_lib.make_mesh()))
    ck.close()
    assert int(state.step) == 10 and meta["step"] == 10
    assert json.loads((workdir / "calibration.json").read_text())["objects"] > 0
    # a step folder copied in from another step (or run) was resumed as that step, the loop
    # counting from its name while the schedule read the step inside: refused, naming it
    import shutil

    from transpose_jax.config import ConfigError

    shutil.copytree(workdir / "checkpoints" / "5", workdir / "checkpoints" / "15")
    with pytest.raises(ConfigError, match=r"checkpoints/15: the folder of step 15 holds step 5"):
        train_lib.train(config, workdir, task=task, datasets=boxes_data())


def test_micro_batches_keep_each_devices_rows():
    """Micro-batch i takes rows i, i + k, …: a device's contiguous block of B / devices rows
    (a multiple of k) splits into its own share of every micro-batch."""
    x = np.arange(8)[:, None] * np.ones((1, 3))
    out = train_lib.micro_batches({"x": jnp.asarray(x)}, 2)["x"]
    assert out.shape == (2, 4, 3)
    np.testing.assert_array_equal(out[:, :, 0], [[0, 2, 4, 6], [1, 3, 5, 7]])


def test_accumulated_micro_batches_make_the_whole_batchs_update():
    """train.accumulate=2 runs the batch as two micro-batches and makes one update from their
    mean gradient: the whole batch's where both hold as many objects and depth pixels (four
    images of two boxes each, depth everywhere); the depth loss's pixel counts add up over the
    micro-batches; a batch the devices times k do not divide is refused."""

    class Pairs(BoxesDataset):
        def __len__(self) -> int:
            return 4

        def __getitem__(self, i: int) -> dict:
            record = super().__getitem__([1, 4, 3, 6][i])
            assert len(record["labels"]) == 2
            return {**record, "depth": np.full((64, 64), 1.2, np.float32)}

    mesh = train_lib.make_mesh()
    ds = Pairs()
    models = train_lib.device_models(pipeline.model_arrays(ds.models, 64, 0), mesh)
    results = []
    for k in (1, 2):
        overrides = (*OVERRIDES, "data.batch_size=4", f"train.accumulate={k}")
        config = load_config(REPO / "configs" / "tiny.py", overrides)
        task = train_lib.build_task(config)
        with pipeline.build_loader(ds, config.data.to_dict(), train=False) as loader:
            batch = train_lib.device_batch(next(iter(loader)), mesh)
        state, metrics = train_lib.make_train_step(config, task=task, mesh=mesh)(
            train_lib.init_state(task, mesh), batch, models
        )
        results.append((jax.device_get(metrics), jax.device_get(state.params)))
    (m1, p1), (m2, p2) = results
    for key in ("loss", "class", "patch", "pose", "depth", "depth_valid_pixels", "grad_norm"):
        assert m2[key] == pytest.approx(m1[key], rel=1e-4), key
    # Adam's first step is lr·g/(|g| + eps), ±lr where g is not tiny: rounding in a near-zero
    # gradient moves it by a few 1e-6; 1e-5 is 1 % of the step (lr 1e-3)
    for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p2), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5)
    message = r"batch_size=2 must be a multiple of config.train.accumulate=4"
    with pytest.raises(train_lib.config_lib.ConfigError, match=message):
        load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "train.accumulate=4"))
    with pytest.raises(ValueError, match=r"does not split into config.train.accumulate=3"):
        train_lib.micro_batches({"image": jnp.zeros((4, 2))}, 3)


@pytest.mark.parametrize("k", [1, 2])
def test_each_micro_batch_draws_its_own_dropout_key(monkeypatch, k):
    """Step s draws from fold_in(rng, s), micro-batch i from fold_in(that, i): the micro-batches'
    dropout differs, and a resumed run (same rng and step) draws the same. A stand-in loss
    w·u with u uniform from its key makes the update −mean(u_i) under SGD at lr 1."""
    import optax

    def forward_losses(task, params, batch_stats, batch, models, rng, *, train):
        loss = jnp.sum(params["w"] * jax.random.uniform(rng, (3,)))
        return loss, {"loss": loss}, {}

    monkeypatch.setattr(train_lib, "forward_losses", forward_losses)
    tx = optax.sgd(1.0)
    params = {"w": jnp.zeros(3)}
    task = train_lib.Task(modules={}, tx=tx, labels={"w": "default"},
                          schedule=optax.constant_schedule(1.0), matcher={}, loss={},
                          depth_loss={}, image_size=(1, 1), seed=0, refine_window=1,
                          abstract_variables=(params, {}), accumulate=k)  # fmt: skip
    raw = jax.random.key_data(jax.random.key(7))
    state = train_lib.TrainState(params=params, batch_stats={}, opt_state=tx.init(params),
                                 step=jnp.int32(5), rng=raw)  # fmt: skip
    new, _ = jax.jit(lambda s, b: train_lib._train_step(task, s, b, {}))(
        state, {"image": jnp.zeros((4, 1))}
    )
    step_key = jax.random.fold_in(jax.random.wrap_key_data(raw), 5)
    keys = [jax.random.fold_in(step_key, i) for i in range(k)] if k > 1 else [step_key]
    want = -np.mean([jax.random.uniform(key, (3,)) for key in keys], axis=0)
    np.testing.assert_allclose(new.params["w"], want, rtol=1e-6)


def test_an_unwritable_workdir_of_a_multi_host_run_stops_this_process_alone(
    tiny, tmp_path, monkeypatch
):
    """Only process 0 probes the workdir; the others go on to the first collectives, so its
    refusal carries the note that makes bin/train exit this process at once (not at JAX's
    shutdown barrier, waiting for processes blocked in a collective)."""
    config, task = tiny

    def unwritable(workdir):
        raise train_lib.config_lib.ConfigError(f"--workdir {workdir}: cannot write the run there")

    monkeypatch.setattr(run_folder, "make_workdir", unwritable)
    monkeypatch.setattr(train_lib.jax, "process_count", lambda: 2)
    with pytest.raises(train_lib.config_lib.ConfigError, match="cannot write the run") as e:
        train_lib.train(config, tmp_path / "run", task=task, datasets=boxes_data())
    assert e.value.__notes__ == [f"process 0 of 2 {run_folder.ALONE}"]


def test_the_jitted_step_keeps_the_average_across_a_save_and_resume(tmp_path):
    """optimizer.ema_decay through the donated, jitted step: the average follows its recurrence
    (d_1 = 2/11, d_2 = 3/12 at decay 0.5) of the parameters the steps make, and a step from a
    saved and restored state gives the uninterrupted one's parameters, average and count."""
    from transpose_jax import optim

    config = load_config(REPO / "configs" / "tiny.py",
                         (*OVERRIDES, "train.stage=depth", "optimizer.ema_decay=0.5"))  # fmt: skip
    task, mesh = train_lib.build_task(config), train_lib.make_mesh()
    ds = BoxesDataset(n=2)
    with pipeline.build_loader(ds, config.data.to_dict(), train=False) as loader:
        batch = train_lib.device_batch(next(iter(loader)), mesh)
    models = train_lib.device_models(pipeline.model_arrays(ds.models, 64, 0), mesh)
    step = train_lib.make_train_step(config, task=task, mesh=mesh)
    # as bin/train starts a fresh run: through load_pretrained, which restarts the average
    state = train_lib.load_pretrained(train_lib.init_state(task, mesh), {}, task, mesh)
    thetas = [jax.device_get(state.params)]
    for _ in range(2):
        state, _ = step(state, batch, models)
        thetas.append(jax.device_get(state.params))
    want = thetas[0]
    for n, theta in enumerate(thetas[1:], start=1):
        d = (1 + n) / (10 + n)
        want = jax.tree.map(lambda e, p, d=d: e + (1 - d) * (p - e), want, theta)
    average = jax.device_get(optim.inference_params(state.opt_state, state.params))
    for a, b in zip(jax.tree.leaves(average), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    ck = Checkpointer(tmp_path / "ck", keep=2, async_save=False)
    ck.save(2, state, {"step": 2})
    restored, _ = ck.restore(train_lib.abstract_state(task, mesh))
    ck.close()
    on, _ = step(state, batch, models)
    resumed, _ = step(restored, batch, models)
    for a, b in zip(jax.tree.leaves(jax.device_get(on)), jax.tree.leaves(jax.device_get(resumed)),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(a, b)
    assert int(optim._ema_state(resumed.opt_state).count) == 3


def test_a_workdir_that_is_the_dataset_root_is_refused(tmp_path, monkeypatch):
    """--workdir equal to data.root put the run's camera.json over the synthetic dataset's;
    "--workdir=~/x" (no shell expands ~ after =) made a folder named "~" in the working
    directory. Both paths are expanded, and the two refused as one folder."""
    from transpose_jax.config import ConfigError

    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "data.root=~/data"))
    with pytest.raises(ConfigError, match=r"--workdir .*data is config.data.root"):
        train_lib.train(config, "~/data")
    assert not (tmp_path / "~").exists()


def test_a_workdir_refused_is_refused_before_the_data_render(tmp_path):
    """A --workdir that is a file (or a run another bin/train holds) was refused only after the
    synthetic dataset had rendered, minutes later."""
    from transpose_jax.config import ConfigError

    (tmp_path / "afile").write_text("")
    config = load_config(
        REPO / "configs" / "tiny.py", (*OVERRIDES, f"data.root={tmp_path / 'data'}")
    )
    with pytest.raises(ConfigError, match=r"--workdir .*afile: a file, not a folder"):
        train_lib.train(config, tmp_path / "afile")
    assert not (tmp_path / "data").exists()
    (tmp_path / "home").mkdir()  # an existing folder that is no run: nothing made in it
    bad = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "train.init_depth=nowhere"))
    with pytest.raises(FileNotFoundError, match="nowhere"):  # refused after the data are read
        train_lib.train(bad, tmp_path / "home", datasets=boxes_data())
    assert not any((tmp_path / "home").iterdir())
