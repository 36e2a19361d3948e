"""Checkpointer: round trip, keep-K, errors, and a kill -9 in the middle of a save."""

from __future__ import annotations

import logging
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from transpose_jax.checkpoint import Checkpointer

REPO = pathlib.Path(__file__).resolve().parents[1]


def _state(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "params": {"w": jnp.asarray(rng.normal(size=(4, 3)), jnp.float32)},
        "step": jnp.asarray(seed, jnp.int32),
        "rng": jax.random.key_data(jax.random.key(seed)),
    }


def test_round_trip_keep_and_select(tmp_path):
    ck = Checkpointer(tmp_path / "ck", keep=2)
    for s in (1, 2, 3):
        ck.save(s, _state(s), {"data": {"position": s}, "note": "x"})
    ck.wait()
    assert ck.all_steps() == [2, 3]
    state, meta = ck.restore(_state(0))
    assert meta == {"data": {"position": 3}, "note": "x"}
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(_state(3)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    state2, meta2 = ck.restore(_state(0), step=2)
    assert meta2["data"]["position"] == 2 and int(state2["step"]) == 2
    with pytest.raises(FileNotFoundError, match="step 1"):
        ck.restore(_state(0), step=1)
    ck.close()


def test_empty_directory_and_bad_keep(tmp_path):
    ck = Checkpointer(tmp_path / "empty", keep=1)
    assert ck.latest_step() is None
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        ck.restore(_state(0))
    ck.close()
    with pytest.raises(ValueError, match="keep_checkpoints"):
        Checkpointer(tmp_path / "bad", keep=0)
    # a run killed while saving its first step leaves only orbax's temporary folder
    (tmp_path / "killed" / "4.orbax-checkpoint-tmp-123").mkdir(parents=True)
    reader = Checkpointer(tmp_path / "killed", keep=1, read_only=True)
    with pytest.raises(FileNotFoundError, match=r"steps present: \[\]; unfinished saves, of a "
                       r"run stopped while saving: \['4\.orbax-checkpoint-tmp-123'\]"):  # fmt: skip
        reader.restore(_state(0))
    reader.close()


CHILD = textwrap.dedent(
    """
    import os, signal, sys, time
    import jax.numpy as jnp, numpy as np
    from transpose_jax.checkpoint import Checkpointer

    directory = sys.argv[1]
    ck = Checkpointer(directory, keep=3)
    ck.save(1, {"w": jnp.full((8,), 1.0)}, {"step": 1})
    ck.wait()
    big = {f"w{i}": jnp.asarray(np.random.default_rng(i).normal(size=(1024, 1024)), jnp.float32)
           for i in range(48)}
    ck.save(2, big, {"step": 2})
    deadline = time.time() + 60
    while time.time() < deadline:
        if any(not name.isdigit() for name in os.listdir(directory)):
            print("SAVE-IN-PROGRESS", flush=True)
            os.kill(os.getpid(), signal.SIGKILL)
        time.sleep(0.001)
    print("NO-TMP-SEEN", flush=True)
    """
)


def test_kill_during_save_keeps_previous_checkpoint(tmp_path):
    directory = tmp_path / "ck"
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(directory)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert "SAVE-IN-PROGRESS" in proc.stdout
    leftovers = [p.name for p in directory.iterdir() if not p.name.isdigit()]
    assert leftovers, "the kill should have left a half-written step behind"
    ck = Checkpointer(directory, keep=3)
    assert ck.latest_step() == 1
    state, meta = ck.restore({"w": jnp.zeros((8,))})
    np.testing.assert_array_equal(np.asarray(state["w"]), np.ones(8))
    assert meta == {"step": 1}
    ck.save(2, {"w": jnp.full((8,), 2.0)}, {"step": 2})
    ck.wait()
    assert ck.all_steps() == [1, 2]
    assert not [p.name for p in directory.iterdir() if not p.name.isdigit()]
    ck.close()


def _damaged(tmp_path: pathlib.Path, how: str) -> pathlib.Path:
    """Steps 1 and 2 of a small state saved, then step 2 damaged: its array files zeroed (orbax:
    ValueError DATA_LOSS / OUT_OF_RANGE) or its ``meta`` deleted (orbax: KeyError)."""
    directory = tmp_path / "ck"
    ck = Checkpointer(directory, keep=3, async_save=False)
    for s in (1, 2):
        ck.save(s, _state(s), {"step": s})
    ck.close()
    if how == "zeroed":
        for p in (directory / "2" / "state").rglob("*"):
            if p.is_file() and p.parent.name == "d":  # the OCDBT data files
                p.write_bytes(b"\0" * p.stat().st_size)
    else:
        shutil.rmtree(directory / "2" / "meta")
    return directory


@pytest.mark.parametrize("how", ["zeroed", "no_meta"])
def test_a_damaged_newest_step_is_named_and_resuming_falls_back(tmp_path, caplog, how):
    """Reading the damaged newest step names its folder and the older step that restores;
    resuming restores that one with a warning and sets the damaged folder aside (kept), so the
    run can save that step again."""
    from transpose_jax.checkpoint import CheckpointDamaged
    from transpose_jax.config import USER_ERRORS

    directory = _damaged(tmp_path, how)
    reader = Checkpointer(directory, keep=3, read_only=True)
    with pytest.raises(CheckpointDamaged) as info:
        reader.restore(_state(0))
    message = str(info.value)
    assert f"{directory / '2'}: checkpoint step 2 cannot be read" in message, message
    assert "step 1 restores" in message, message
    assert isinstance(info.value, USER_ERRORS)
    with caplog.at_level(logging.WARNING, logger="transpose_jax.checkpoint"):
        step, _, meta = reader.restore_newest_intact(_state(0))
    assert (step, meta) == (1, {"step": 1})
    assert f"{directory / '2'}: checkpoint step 2 cannot be read" in caplog.text
    assert (directory / "2").is_dir()  # read-only: nothing renamed
    reader.close()

    ck = Checkpointer(directory, keep=3, async_save=False)
    step, state, meta = ck.restore_newest_intact(_state(0))
    assert (step, meta, int(state["step"])) == (1, {"step": 1}, 1)
    assert ck.all_steps() == [1] and (directory / "2.damaged").is_dir()
    ck.save(2, _state(2), {"step": 2})
    ck.wait()
    assert ck.restore(_state(0))[1] == {"step": 2}
    ck.close()


def test_no_readable_step_names_every_folder(tmp_path):
    from transpose_jax.checkpoint import CheckpointDamaged

    directory = _damaged(tmp_path, "no_meta")
    shutil.rmtree(directory / "1" / "meta")
    ck = Checkpointer(directory, keep=3)
    with pytest.raises(CheckpointDamaged, match=r"no older step restores either"):
        ck.restore(_state(0))
    with pytest.raises(CheckpointDamaged, match=r"can be read: .*ck/2: .* \| .*ck/1: "):
        ck.restore_newest_intact(_state(0))
    assert ck.all_steps() == [1, 2]  # nothing set aside when nothing restores
    ck.close()


def test_a_damaged_step_prints_its_error_alone(tmp_path):
    """orbax leaves a failed task or unawaited read per array of a step that fails to read,
    each printed with its traceback when collected (30,000 lines from ``bin/evaluate`` on a
    small run); the reader prints nothing but the error naming the folder."""
    directory = tmp_path / "ck"
    many = {f"a{i}": jnp.full((8, 8), float(i)) for i in range(64)}  # 64 arrays, 64 reads
    ck = Checkpointer(directory, keep=3, async_save=False)
    for s in (1, 2):
        ck.save(s, {**many, "step": jnp.asarray(s)}, {"step": s})
    ck.close()
    for p in (directory / "2" / "state").rglob("*"):
        if p.is_file() and p.parent.name == "d":
            p.write_bytes(b"\0" * p.stat().st_size)
    code = textwrap.dedent(
        f"""
        import gc, jax.numpy as jnp
        from transpose_jax.checkpoint import Checkpointer, CheckpointDamaged
        abstract = {{**{{f"a{{i}}": jnp.zeros((8, 8)) for i in range(64)}}, "step": jnp.asarray(0)}}
        ck = Checkpointer({str(directory)!r}, keep=3, read_only=True)
        try:
            ck.restore(abstract)
        except CheckpointDamaged as e:
            print("ERROR", e)
        step, _, _ = ck.restore_newest_intact(abstract)
        print("RESUMED", step)
        gc.collect()
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                          timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"ERROR {directory / '2'}: checkpoint step 2 cannot be read" in proc.stdout
    assert "See full TensorStore details" not in proc.stdout  # not its multi-line spec
    assert "RESUMED 1" in proc.stdout
    # Beside the resume's warning, only what TensorStore's C++ callbacks print themselves now
    # and then (checkpoint.py): "RuntimeError: Event loop is closed" from asyncio, 6 lines a
    # copy, copies of two threads interleaved. Before the filter: 494 to 41,507 lines.
    noise = [line for line in proc.stderr.splitlines()
             if not line.startswith("WARNING:transpose_jax.checkpoint:")]  # fmt: skip
    leftovers = ("never retrieved", "never awaited", "/orbax/", "tensorstore", "DATA_LOSS")
    assert not [line for line in noise if any(s in line for s in leftovers)], noise
    assert len(noise) <= 30, noise


TWO_DEVICE_SAVE = textwrap.dedent(
    """
    import sys
    import jax, jax.numpy as jnp, numpy as np
    import orbax.checkpoint as ocp
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    from transpose_jax.checkpoint import Checkpointer

    assert jax.device_count() == 2, jax.devices()
    mesh = Mesh(np.array(jax.devices()), ("data",))
    split, whole = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())
    w = jax.device_put(jnp.arange(8.0).reshape(4, 2), split)
    ck = Checkpointer(sys.argv[1], keep=2, async_save=False)
    ck.save(1, {"w": w, "step": jax.device_put(jnp.asarray(1), whole)}, {"step": 1})
    ck.close()
    ck = Checkpointer(sys.argv[1], keep=2, read_only=True)
    state, _ = ck.restore({"w": jax.ShapeDtypeStruct((4, 2), jnp.float32, sharding=whole),
                           "step": jax.ShapeDtypeStruct((), jnp.int32, sharding=whole)})
    assert state["w"].sharding == whole, state["w"].sharding
    np.testing.assert_array_equal(np.asarray(state["w"]), np.arange(8.0).reshape(4, 2))
    # a partial read places what it reads as asked too: split again, the step left unread
    state, _ = ck.restore({"w": jax.ShapeDtypeStruct((4, 2), jnp.float32, sharding=split),
                           "step": jax.ShapeDtypeStruct((), jnp.int32, sharding=whole)},
                          only=lambda path: path == "w")
    assert state["w"].sharding == split and state["step"] is ocp.PLACEHOLDER, state
    np.testing.assert_array_equal(np.asarray(state["w"]), np.arange(8.0).reshape(4, 2))
    print("RESHARDED")
    """
)


def test_restore_into_another_mesh(tmp_path):
    """A state saved split over a 2-device mesh restores replicated on that mesh, split by a
    partial read, and on the one device of this process (a run trained on several devices,
    evaluated on one), in full and partially."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    proc = subprocess.run(
        [sys.executable, "-c", TWO_DEVICE_SAVE, str(tmp_path / "ck")],
        capture_output=True, text=True, timeout=120, cwd=REPO,
        env={**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"},
    )  # fmt: skip
    assert proc.returncode == 0 and "RESHARDED" in proc.stdout, proc.stderr[-3000:]
    ck = Checkpointer(tmp_path / "ck", keep=2, read_only=True)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    abstract = {"w": jax.ShapeDtypeStruct((4, 2), jnp.float32, sharding=device),
                "step": jax.ShapeDtypeStruct((), jnp.int32, sharding=device)}  # fmt: skip
    state, meta = ck.restore(abstract)
    assert meta == {"step": 1} and int(state["step"]) == 1
    assert state["w"].sharding == device
    np.testing.assert_array_equal(np.asarray(state["w"]), np.arange(8.0).reshape(4, 2))
    state, _ = ck.restore(abstract, only=lambda path: path == "w")
    assert state["w"].sharding == device and int(state["w"].sum()) == 28
    ck.close()


def test_a_damaged_step_names_the_newest_older_step_that_restores(tmp_path):
    """Of steps 1-3 with step 3 damaged, the error points at step 2 (not the oldest), and an
    explicit step restores that step's arrays."""
    from transpose_jax.checkpoint import CheckpointDamaged

    directory = tmp_path / "ck"
    ck = Checkpointer(directory, keep=3, async_save=False)
    for s in (1, 2, 3):
        ck.save(s, _state(s), {"step": s})
    ck.close()
    shutil.rmtree(directory / "3" / "meta")
    reader = Checkpointer(directory, keep=3, read_only=True)
    with pytest.raises(CheckpointDamaged, match=r"step 2 restores: move .*ck/3 aside to use "
                       r"it, or give --step 2 to bin/evaluate or bin/predict"):  # fmt: skip
        reader.restore(_state(0))
    state, meta = reader.restore(_state(0), step=1)
    assert meta == {"step": 1} and int(state["step"]) == 1
    np.testing.assert_array_equal(state["params"]["w"], _state(1)["params"]["w"])
    reader.close()


def test_a_partial_restore_reads_only_the_arrays_asked_for(tmp_path):
    """``only=``: inference reads the parameters and the average, not Adam's moments (orbax
    placeholders come back). The whole tree is still compared with the saved one, the same
    reader restores in full after it, and a damaged step is still named."""
    import orbax.checkpoint as ocp

    from transpose_jax.checkpoint import CheckpointDamaged, CheckpointMismatch

    def full(seed):
        rng = np.random.default_rng(seed + 100)
        moments = {"mu": jnp.asarray(rng.normal(size=(4, 3)), jnp.float32)}
        average = {"w": jnp.asarray(rng.normal(size=(4, 3)), jnp.float32)}
        return {**_state(seed), "opt_state": [moments, {"params_ema": average}]}

    directory = tmp_path / "ck"
    ck = Checkpointer(directory, keep=3, async_save=False)
    for s in (1, 2):
        ck.save(s, full(s), {"step": s})
    ck.close()
    reader = Checkpointer(directory, keep=3, read_only=True)
    asked = []

    def only(path):
        asked.append(path)
        return not path.startswith("opt_state/") or "/params_ema/" in path

    state, meta = reader.restore(full(0), only=only)
    assert meta == {"step": 2} and int(state["step"]) == 2
    assert sorted(asked) == [
        "opt_state/0/mu",
        "opt_state/1/params_ema/w",
        "params/w",
        "rng",
        "step",
    ]
    assert state["opt_state"][0]["mu"] is ocp.PLACEHOLDER
    for got, want in ((state["params"]["w"], full(2)["params"]["w"]),
                      (state["opt_state"][1]["params_ema"]["w"],
                       full(2)["opt_state"][1]["params_ema"]["w"])):  # fmt: skip
        assert isinstance(got, jax.Array)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    whole, _ = reader.restore(full(0), step=1)  # the full read after a partial one, same reader
    np.testing.assert_array_equal(whole["opt_state"][0]["mu"], full(1)["opt_state"][0]["mu"])
    # an array it does not read must still fit: another optimiser's state is refused
    other = full(0)
    other["opt_state"][0]["mu"] = jnp.zeros((5, 3))
    with pytest.raises(CheckpointMismatch, match=r"opt_state/0/mu: shape \(4, 3\) saved"):
        reader.restore(other, only=only)
    with pytest.raises(KeyError, match="a fault of the predicate"):  # not "damaged files"
        reader.restore(full(0), only=lambda path: {}["a fault of the predicate"])
    reader.close()
    # a step whose tree metadata is gone (an older orbax's) is read whole, not refused
    (directory / "1" / "state" / "_METADATA").unlink()
    reader = Checkpointer(directory, keep=3, read_only=True)
    old, _ = reader.restore(full(0), step=1, only=only)
    np.testing.assert_array_equal(old["opt_state"][0]["mu"], full(1)["opt_state"][0]["mu"])
    reader.close()
    # damaged files are named, whichever part of the step is gone
    for damage in ("meta", "data", "state"):
        directory = tmp_path / f"ck_{damage}"
        ck = Checkpointer(directory, keep=3, async_save=False)
        for s in (1, 2):
            ck.save(s, full(s), {"step": s})
        ck.close()
        if damage == "data":  # the OCDBT data files zeroed
            for f in (directory / "2" / "state").rglob("*"):
                if f.is_file() and f.parent.name == "d":
                    f.write_bytes(b"\0" * f.stat().st_size)
        else:
            shutil.rmtree(directory / "2" / damage)
        reader = Checkpointer(directory, keep=3, read_only=True)
        with pytest.raises(CheckpointDamaged, match=r"/2: checkpoint step 2 cannot be read.*"
                           r"step 1 restores"):  # fmt: skip
            reader.restore(full(0), only=only)
        reader.close()


def test_a_failed_background_save_is_raised_at_the_next_check_naming_the_newest_step(tmp_path):
    """A save that fails in orbax's thread (a full disk; here a meta that JSON cannot write) was
    noticed only at the next save, one interval late, and the messages named the step whose save
    had merely started."""
    import time

    from transpose_jax.checkpoint import CheckpointSaveError

    ck = Checkpointer(tmp_path / "ck", keep=3)
    ck.save(1, _state(1), {"step": 1})
    ck.wait()
    ck.save(2, _state(2), {"step": object()})
    message = (r"ck: the save of step 2 failed \(TypeError: Object of type object is not JSON "
               r"serializable\); the newest complete checkpoint is step 1: free space")  # fmt: skip
    with pytest.raises(CheckpointSaveError, match=message):
        for _ in range(300):  # the thread ends within a second or so
            ck.check()
            time.sleep(0.1)
    assert ck.all_steps() == [1] and ck.newest_complete() == 1
    ck.check()  # raised once
    ck.save(3, _state(3), {"step": 3})
    assert ck.newest_complete() == 3
    ck.close()
