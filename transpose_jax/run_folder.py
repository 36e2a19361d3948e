"""The run folder of ``bin/train``: checked before the data render, then made, proven writable
and locked (``train.lock``, an exclusive ``flock``) before anything is written there, so a
refused config, a read-only disk or a second ``bin/train`` on the same folder is one error
naming ``--workdir``.

On a multi-host run only the primary process does this; its refusal carries a note
(:data:`ALONE`, :func:`note_alone`) that makes ``bin/train`` exit that process at once rather
than wait for the others at JAX's shutdown barrier.
"""

from __future__ import annotations

import logging
import os
import pathlib
from typing import Any

import jax

from transpose_jax.config import ConfigError

log = logging.getLogger(__name__)

#: The note on an error that one process of a multi-host run raised without the others.
ALONE = "stopped without the other processes"


def check_existing(workdir: pathlib.Path, lock: list[Any]) -> None:
    """Refuse a ``--workdir`` that is a file, and take the lock of a run folder (one holding
    ``train.lock``) into ``lock``, before the data render and without creating anything: a
    refused run leaves no folder behind.

    Raises:
      ConfigError: a file, or another process holds the lock (noted as this process's alone).
    """
    if not workdir.exists():
        return
    try:
        if not workdir.is_dir():
            raise ConfigError(f"--workdir {workdir}: a file, not a folder")
        if (workdir / "train.lock").is_file():
            lock.append(lock_workdir(workdir))
    except ConfigError as error:
        note_alone(error)
        raise


def claim_workdir(workdir: pathlib.Path, lock: list[Any]) -> None:
    """Make (or find) the run folder, prove it writable and take its lock into ``lock``; a
    refusal on the primary process of a multi-host run is noted as its alone (the others go on
    to the first collectives).

    Raises:
      ConfigError: from :func:`make_workdir` or :func:`lock_workdir`.
    """
    try:
        make_workdir(workdir)
        if not lock:
            lock.append(lock_workdir(workdir))
    except ConfigError as error:
        note_alone(error)
        raise


def note_alone(error: BaseException) -> None:
    """Note on ``error`` that this process of a multi-host run raised it alone (the others go
    on to the first collectives: ``bin/train`` then exits without waiting for them)."""
    if jax.process_count() > 1:
        error.add_note(f"process {jax.process_index()} of {jax.process_count()} {ALONE}")


def make_workdir(workdir: pathlib.Path) -> None:
    """Create the run folder (or find it) and prove that it and its ``checkpoints`` folder take
    files, before any training: a read-only or full disk is one error naming ``--workdir``, not
    a traceback at the first save.

    Raises:
      ConfigError: the folder cannot be made or written, with the system's reason.
    """
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        (workdir / "checkpoints").mkdir(exist_ok=True)  # a file of that name: FileExistsError
        for folder in (workdir, workdir / "checkpoints"):
            probe = folder / f".write-probe-{os.getpid()}"
            try:  # a block of data: an empty file takes no block of a full disk
                probe.write_bytes(b"\0" * 65536)
            finally:
                probe.unlink(missing_ok=True)
    except OSError as e:
        raise ConfigError(
            f"--workdir {workdir}: cannot write the run there ({e.strerror or e}"
            f"{': ' + str(e.filename) if e.filename else ''}); give a writable folder"
        ) from None


def lock_workdir(workdir: pathlib.Path) -> Any:
    """Take the run folder's lock (``workdir/train.lock``, an exclusive ``flock``, released when
    the returned file is closed or the process ends): a second ``bin/train`` on the folder would
    clean up the first's save in flight and write over its ``metrics.jsonl``.

    Raises:
      ConfigError: another process holds it, naming the folder and that process's id.
    """
    import fcntl

    handle = open(workdir / "train.lock", "a+")  # held past this function: no `with`
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "?"
        handle.close()
        raise ConfigError(
            f"--workdir {workdir}: another bin/train (pid {holder}) is training in it; wait "
            "for it to stop, or give another folder"
        ) from None
    except OSError as e:  # a file system without flock (some NFS mounts): train unguarded
        log.warning("--workdir %s: cannot lock %s (%s); a second bin/train on this folder "
                    "would not be refused", workdir, handle.name, e.strerror or e)  # fmt: skip
    handle.truncate(0)
    handle.write(f"{os.getpid()}\n")
    handle.flush()
    return handle
