"""The run folder: refused before the data render when it is a file or locked, made and proven
writable, locked against a second bin/train."""

from __future__ import annotations

import logging
import pathlib

import pytest

from transpose_jax import run_folder
from transpose_jax.config import ConfigError


def test_a_file_system_without_locks_trains_with_a_warning(tmp_path, monkeypatch, caplog):
    """flock fails with ENOLCK on some NFS mounts: that is no other bin/train, and the run goes
    on unguarded, saying so."""
    import errno
    import fcntl

    def no_locks(*args):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    with caplog.at_level(logging.WARNING, logger="transpose_jax.run_folder"):
        run_folder.lock_workdir(tmp_path).close()
    assert "cannot lock" in caplog.text and "No locks available" in caplog.text


def test_an_unwritable_workdir_is_one_error_naming_it(tmp_path, monkeypatch):
    """A read-only disk failed at the first config.json write with a traceback (twice over: the
    clean-up of the temporary file failed too); now one ConfigError names --workdir."""
    import errno

    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ConfigError, match=r"--workdir .*file/run: cannot"):
        run_folder.make_workdir(blocker / "run")
    (tmp_path / "odd").mkdir()
    (tmp_path / "odd" / "checkpoints").write_text("")  # a 137-line orbax traceback before
    odd = r"--workdir .*odd: cannot write the run there \(File exists"
    with pytest.raises(ConfigError, match=odd):
        run_folder.make_workdir(tmp_path / "odd")

    def read_only(self, data):
        raise OSError(errno.EROFS, "Read-only file system", str(self))

    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    monkeypatch.setattr(pathlib.Path, "write_bytes", read_only)
    message = (r"--workdir .*run: cannot write the run there \(Read-only file system: "
               r".*run/.write-probe-\d+\); give a writable folder")  # fmt: skip
    with pytest.raises(ConfigError, match=message):
        run_folder.make_workdir(tmp_path / "run")
