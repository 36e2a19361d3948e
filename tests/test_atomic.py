"""Whole-file writes (atomic.write_atomic): the run files and converted weights."""

import pathlib

import pytest

from transpose_jax import atomic


def test_run_files_are_replaced_whole(tmp_path, monkeypatch):
    """calibration.json and config.json go through a temporary file and os.replace: a write
    that dies part way (a kill, a full disk) leaves the previous file, never a truncated one
    that a rerun would take for a finished calibration."""
    target = tmp_path / "calibration.json"
    atomic.write_atomic(target, '{"w1": 0.5}\n')
    assert target.read_text() == '{"w1": 0.5}\n'

    def dies(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "fsync", dies)
    with pytest.raises(OSError, match="No space left"):
        atomic.write_atomic(target, '{"w1": [0.1, 0.2, 0.3], "depth_offset": [0.0]}\n')
    assert target.read_text() == '{"w1": 0.5}\n'
    assert [p.name for p in tmp_path.iterdir()] == ["calibration.json"]  # no temporary left


def test_a_failed_write_raises_its_own_error_not_the_clean_ups(tmp_path, monkeypatch):
    """On a read-only disk the rename fails and so does the removal of the temporary file: the
    error raised is the first, without the clean-up's chained to it."""
    import errno

    def fail(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(atomic.os, "replace", fail)
    monkeypatch.setattr(pathlib.Path, "unlink", fail)
    with pytest.raises(OSError, match="Read-only") as e:
        atomic.write_atomic(tmp_path / "x.json", "{}")
    assert e.value.__context__ is None
