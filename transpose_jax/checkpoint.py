"""Checkpoints with orbax: the train state plus a JSON record (data position, calibration, config).

Layout under ``<workdir>/checkpoints``: one folder per saved step, each with ``state/`` (the
TrainState arrays) and ``meta/`` (JSON). orbax writes a step into a temporary folder and renames
it only when every file is written, so a process killed during a save (``kill -9`` included) leaves
the previous steps intact; the half-written folder is ignored and removed by the next
:class:`Checkpointer` on the same directory.

A complete step whose files were damaged later (a zeroed or truncated file, a deleted ``meta/``)
raises :class:`CheckpointDamaged` naming its folder. Resuming
(:meth:`Checkpointer.restore_newest_intact`) falls back on the newest older step that restores,
with a warning, and renames the damaged folder ``<step>.damaged``; an explicit
:meth:`Checkpointer.restore` (evaluation, prediction, another run's init) refuses, naming the
older step that restores. That error is all a failed read prints: the traceback orbax leaves
behind for each array it could not read is dropped (:func:`_silence_orbax_leftovers`).

A save runs in a background thread; one that fails there (a full disk) is raised as
:class:`CheckpointSaveError` at the next :meth:`Checkpointer.check`, :meth:`~Checkpointer.save`
or :meth:`~Checkpointer.wait`, naming the step, the reason and the newest complete step.
"""

from __future__ import annotations

import gc
import logging
import pathlib
import sys
import types
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import jax
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

from transpose_jax.config import ConfigError

log = logging.getLogger(__name__)


class CheckpointMismatch(ConfigError):
    """A saved state whose tree or shapes differ from the networks it is restored into."""


class CheckpointSaveError(RuntimeError):
    """A save that did not reach the disk (no space, no permission); the message names the
    checkpoint folder, the step, the reason and the newest complete step, which still restores."""


class CheckpointDamaged(ConfigError):
    """A saved step whose folder cannot be read (truncated, zeroed or deleted files); the message
    names the folder."""


class Checkpointer:
    """Save every call it is given, keep the newest ``keep``, restore the newest or a chosen step.

    Args:
      directory: the checkpoint folder (created when missing).
      keep: how many steps to keep (``config.train.keep_checkpoints``); older ones are deleted.
      async_save: write in a background thread; :meth:`wait` (or the next save) blocks on it.
      read_only: only restore: the folder is neither created nor cleaned of the unfinished saves
        of a run still training (another run reading its networks, an evaluation).
    """

    def __init__(
        self,
        directory: str | pathlib.Path,
        *,
        keep: int,
        async_save: bool = True,
        read_only: bool = False,
    ):
        if keep < 1:
            raise ConfigError(f"config.train.keep_checkpoints must be >= 1, got {keep}")
        self.directory = pathlib.Path(directory).absolute()
        self._read_only = read_only
        self._in_flight: int | None = None  # the step of the newest save started
        _silence_orbax_leftovers()  # a failed save leaves its traces as a failed read does
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=keep,
                enable_async_checkpointing=async_save,
                cleanup_tmp_directories=not read_only,  # another process may be saving
                create=not read_only,
            ),
        )

    def latest_step(self) -> int | None:
        """The newest complete step on disk, or None."""
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        """Every complete step on disk, oldest first."""
        return sorted(self._manager.all_steps())

    def save(self, step: int, state: Any, meta: Mapping[str, Any]) -> None:
        """Start saving ``state`` (a pytree of arrays) and ``meta`` (JSON-able) as ``step``
        (after the save in flight, whose failure is raised here).

        Raises:
          CheckpointSaveError: the previous save, or this one's start, failed.
        """
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(dict(meta))
        )
        self._guard(lambda: self._manager.wait_until_finished())
        self._in_flight = int(step)
        self._guard(lambda: self._manager.save(int(step), args=args, force=True))
        log.debug("checkpoint %d: save started in %s", step, self.directory)

    def check(self) -> None:
        """Raise the failure of a background save that has ended, without waiting for one in
        flight (cheap: the training loop asks at each log step).

        Raises:
          CheckpointSaveError: naming the step that failed and the newest complete step.
        """
        self._guard(lambda: self._manager.check_for_errors())
        if not self._manager.is_saving_in_progress():  # ended: joins at once, raising a failure
            self.wait()  # that only the finalize thread holds

    def newest_complete(self) -> int | None:
        """The newest step on disk once the save in flight has ended, whether it failed or not
        (for messages naming the step a rerun resumes from)."""
        try:
            self.wait()
        except CheckpointSaveError:
            pass
        return self._on_disk()

    def _on_disk(self) -> int | None:
        self._manager.reload()  # the cached list may count a step whose save failed
        return self._manager.latest_step()

    def _guard(self, action: Callable[[], Any]) -> Any:
        try:
            return action()
        except Exception as e:
            step, self._in_flight = self._in_flight, None
            try:
                newest = self._on_disk()
            except Exception:  # the folder itself unreadable: the reason above says why
                newest = None
            raise CheckpointSaveError(
                f"{self.directory}: the save of step {step} failed ({type(e).__name__}: "
                f"{_reason(e)}); the newest complete checkpoint is "
                f"{'none yet' if newest is None else f'step {newest}'}: free space there and "
                "run the same command again to resume (another --workdir would start anew)"
            ) from None

    def restore(
        self,
        abstract_state: Any,
        step: int | None = None,
        *,
        only: Callable[[str], bool] | None = None,
    ) -> tuple[Any, dict[str, Any]]:
        """Read ``step`` (default: the newest) into the structure, dtypes and shardings given.

        Args:
          abstract_state: the state pytree or its ``jax.ShapeDtypeStruct`` leaves (with
            ``sharding`` set to place the restored arrays).
          step: which step; None for the newest.
          only: read just the arrays whose path (``"params/detector/…/kernel"``,
            ``"opt_state/3/params_ema/…"``) it accepts; the others are not read and come back
            as ``orbax.checkpoint.PLACEHOLDER`` (inference needs no Adam moments). The whole
            tree is still compared with the saved one.
        Returns:
          (state, meta).
        Raises:
          FileNotFoundError: no checkpoint (or not that step) in the directory.
          CheckpointMismatch: the saved state is not of ``abstract_state``'s networks (another
            model config), naming the first differing entries.
          CheckpointDamaged: the step's folder cannot be read (truncated or zeroed files, a
            deleted part), naming the folder and the newest older step that does restore.
        """
        if step is None:
            step = self.latest_step()
        if step is None or step not in self._manager.all_steps():
            unfinished = sorted(p.name for p in self.directory.glob("*.orbax-checkpoint-tmp*"))
            raise FileNotFoundError(
                f"no checkpoint{'' if step is None else f' at step {step}'} in {self.directory} "
                f"(steps present: {self.all_steps()}"
                + (f"; unfinished saves, of a run stopped while saving: {unfinished}"
                   if unfinished else "") + ")"
            )  # fmt: skip
        abstract = jax.tree.map(_abstract, abstract_state)
        try:
            return self._restore(step, abstract, only)
        except CheckpointDamaged as e:
            older = self._newest_intact(abstract, below=step, only=only)
            hint = (
                f"step {older} restores: move {self.directory / str(step)} aside to use it, or "
                f"give --step {older} to bin/evaluate or bin/predict (rerunning the training "
                "command resumes from it by itself)"
                if older is not None
                else f"no older step restores either (steps present: {self.all_steps()})"
            )
            raise CheckpointDamaged(f"{e}; {hint}") from e.__cause__

    def restore_newest_intact(self, abstract_state: Any) -> tuple[int, Any, dict[str, Any]]:
        """Resume: read the newest step that restores, ``(step, state, meta)``.

        A newer step that cannot be read is logged as a warning naming its folder and, unless the
        Checkpointer is ``read_only``, renamed ``<step>.damaged`` (kept, not deleted), so that the
        resumed run can save that step number again.

        Raises:
          FileNotFoundError: no checkpoint in the directory.
          CheckpointMismatch: the newest step is of other networks than ``abstract_state``'s.
          CheckpointDamaged: no step restores, naming each one's folder.
        """
        steps = self.all_steps()
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        abstract = jax.tree.map(_abstract, abstract_state)
        damaged: list[str] = []
        for step in reversed(steps):
            try:
                state, meta = self._restore(step, abstract)
            except CheckpointDamaged as e:
                damaged.append(str(e))
                continue
            for line in damaged:
                log.warning("%s; resuming from step %d instead", line, step)
            self._set_aside([s for s in steps if s > step])
            return step, state, meta
        raise CheckpointDamaged(
            f"no checkpoint in {self.directory} can be read: " + " | ".join(damaged)
        )

    def _restore(
        self, step: int, abstract: Any, only: Callable[[str], bool] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """One step's ``(state, meta)`` (the arrays ``only`` accepts, :meth:`restore`);
        :class:`CheckpointMismatch` or :class:`CheckpointDamaged` (naming the step folder) when
        it cannot be read."""
        self._check_shapes(step, abstract)
        # a step without orbax's tree metadata (an older orbax's) is read whole: the reader of
        # such steps cannot skip arrays
        partial = (
            only is not None and (self.directory / str(step) / "state" / "_METADATA").is_file()
        )
        if partial:  # outside the try: a fault of the caller's predicate is not damaged files
            item = jax.tree_util.tree_map_with_path(
                lambda path, x: x if only(_path_name(path)) else ocp.PLACEHOLDER, abstract
            )
        _silence_orbax_leftovers()
        try:
            if partial:  # the small meta/ first: a step without it reads no array
                out = self._manager.restore(
                    step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())
                )
                meta = dict(out.meta)
                state = self._read_arrays(step, item)
            else:
                out = self._manager.restore(
                    step,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
                    ),
                )
                state, meta = out.state, dict(out.meta)
        except Exception as e:  # orbax raises ValueError, KeyError, OSError, plain Exception
            # the shapes and tree agree with the saved metadata (or it cannot be read): the
            # step's files are what fails
            gc.collect()  # orbax's leftovers of this read collected (and dropped) now
            text = str(e).split("See full TensorStore details")[0]  # not its multi-line spec
            lines = [line.strip() for line in text.splitlines() if line.strip()]
            detail = "; ".join(lines[:2])
            if len(detail) > 300:
                detail = detail[:300] + " ..."
            raise CheckpointDamaged(
                f"{self.directory / str(step)}: checkpoint step {step} cannot be read, its files "
                f"are damaged or incomplete ({type(e).__name__}: {detail})"
            ) from e
        return state, meta

    def _read_arrays(self, step: int, item: Any) -> Any:
        """Step ``step``'s arrays of ``item``, whose other leaves are orbax placeholders (left
        unread). Read by a handler of its own: the manager's item ``state`` is bound to the
        handler of full restores (``StandardRestore``), which cannot skip arrays."""
        restore_args = jax.tree.map(
            lambda x: (
                x
                if x is ocp.PLACEHOLDER
                else ocp.ArrayRestoreArgs(dtype=x.dtype, sharding=x.sharding)
            ),
            item,
        )
        handler = ocp.PyTreeCheckpointHandler()
        try:
            return handler.restore(
                self.directory / str(step) / "state",
                args=ocp.args.PyTreeRestore(item=item, restore_args=restore_args),
            )
        finally:
            handler.close()

    def _newest_intact(
        self, abstract: Any, below: int, only: Callable[[str], bool] | None = None
    ) -> int | None:
        """The newest step under ``below`` that restores, or None."""
        for step in reversed([s for s in self.all_steps() if s < below]):
            try:
                self._restore(step, abstract, only)
            except (CheckpointDamaged, CheckpointMismatch):
                continue
            return step
        return None

    def _set_aside(self, steps: list[int]) -> None:
        """Rename unreadable step folders ``<step>.damaged`` (orbax ignores them), so the run
        can save those step numbers again; nothing is deleted. Process 0 renames (the folder is
        shared between hosts); every process waits for it, then lists the steps anew."""
        if self._read_only or not steps:
            return
        if jax.process_index() == 0:
            for step in steps:
                folder = self.directory / str(step)
                target = folder.with_name(f"{step}.damaged")
                n = 1
                while target.exists():
                    target, n = folder.with_name(f"{step}.damaged-{n}"), n + 1
                folder.rename(target)
                log.warning("checkpoint step %d moved aside to %s", step, target)
        if jax.process_count() > 1:
            multihost_utils.sync_global_devices(f"checkpoint steps {steps} set aside")
        self._manager.reload()

    def _check_shapes(self, step: int, abstract: Any) -> None:
        """Compare the saved arrays' paths and shapes with ``abstract``'s before reading any."""
        try:
            saved = ocp.StandardCheckpointHandler().metadata(self.directory / str(step) / "state")
        except Exception:  # no metadata to compare with (damaged?): the restore finds out
            return
        have, want = _shapes(saved), _shapes(abstract)
        problems = [f"{k}: not in the checkpoint" for k in sorted(set(want) - set(have))]
        problems += [f"{k}: saved, not in {_whose(k)}" for k in sorted(set(have) - set(want))]
        problems += [
            f"{k}: shape {have[k]} saved, {want[k]} here"
            for k in sorted(set(have) & set(want))
            if have[k] != want[k]
        ]
        if problems:
            problems.sort(key=lambda line: not line.startswith(("params/", "batch_stats/")))
            more = f" and {len(problems) - 4} more" if len(problems) > 4 else ""
            raise CheckpointMismatch(
                f"{self.directory}, step {step}: the saved state does not fit the networks of "
                f"this config ({'; '.join(problems[:4])}{more})"
            )

    def wait(self) -> None:
        """Block until the save in flight (if any) is on disk.

        Raises:
          CheckpointSaveError: it failed.
        """
        self._guard(lambda: self._manager.wait_until_finished())

    def close(self) -> None:
        """Finish the save in flight and release the manager (a failed save, already raised or
        not, is logged here rather than raised over the error being handled)."""
        try:
            self.wait()
        except CheckpointSaveError as e:
            log.error("%s", e)
        self._manager.close()


def _reason(error: BaseException) -> str:
    """The first line of the innermost explicit cause's message (``raise … from``: orbax wraps
    a thread's error in its own; the implicit context may be an unrelated error being handled)."""
    while error.__cause__ is not None:
        error = error.__cause__
    return str(error).splitlines()[0] if str(error) else type(error).__name__


def _whose(path: str) -> str:
    """What a saved entry missing here belongs to: the optimiser's state (set by the config's
    ``optimizer`` keys, such as ``ema_decay``) or the networks (``model``, ``depth``)."""
    return "this config's optimiser state" if path.startswith("opt_state/") else "these networks"


def _from_orbax(exc: BaseException | None) -> bool:
    """Whether ``exc`` is a leftover of a failed orbax read: raised in orbax's or TensorStore's
    code, a TensorStore error (its message carries the ``tensorstore_spec``; raised in C++, it
    may have no Python frame of either), or the ``RuntimeError`` of orbax's closed event loop."""
    if exc is None:
        return False
    if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
        return True
    if "tensorstore_spec" in str(exc):
        return True
    tb: types.TracebackType | None = exc.__traceback__
    while tb is not None:
        name = tb.tb_frame.f_code.co_filename
        if "/orbax/" in name or "tensorstore" in name:
            return True
        tb = tb.tb_next
    return False


class _DropOrbaxLeftovers(logging.Filter):
    """asyncio's "... exception was never retrieved" records of orbax's reads."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not _from_orbax(record.exc_info[1] if record.exc_info else None)


class _ShortenOrbaxErrors(logging.Filter):
    """orbax's own error records (through absl) of a failed background save, each with the
    thread's whole traceback (four of ~80 lines for one full disk): kept as their one line, the
    traceback dropped (:class:`CheckpointSaveError` names the reason)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and _from_orbax(record.exc_info[1]):
            record.exc_info, record.exc_text = None, None
        return True


_silenced = False


def _silence_orbax_leftovers() -> None:
    """When a step fails to read, orbax leaves one failed task or unawaited read per array
    behind; asyncio and the interpreter print each one's traceback when it is collected, during
    the read and later: tens of thousands of lines that bury the one error naming the folder.
    Installed once per process before the first read, this drops those from the unraisable hook,
    asyncio's log and the never-awaited warning; every other unraisable exception, log record and
    warning goes through as before. Left: now and then (about one read in twenty here) a read
    that finishes after orbax closed its event loop has TensorStore's C++ callback print one
    "RuntimeError: Event loop is closed" traceback to stderr itself, past every Python hook."""
    global _silenced
    if _silenced:
        return
    _silenced = True
    previous = sys.unraisablehook

    def hook(unraisable: Any) -> None:
        if not _from_orbax(unraisable.exc_value):
            previous(unraisable)

    sys.unraisablehook = hook
    logging.getLogger("asyncio").addFilter(_DropOrbaxLeftovers())
    logging.getLogger("absl").addFilter(_ShortenOrbaxErrors())
    warnings.filterwarnings(
        "ignore",
        r"coroutine '(_read_array_index_and_device_put|Store\._get_array_metadatas)' was never "
        "awaited",
        RuntimeWarning,
    )


def _path_name(path: tuple[Any, ...]) -> str:
    """``"params/detector/…/kernel"``: a pytree key path with dict keys, attribute names and
    sequence indices alike, so a saved tree and a live one compare."""

    def name(key: Any) -> str:
        for attr in ("key", "name", "idx"):
            if hasattr(key, attr):
                return str(getattr(key, attr))
        return str(key)

    return "/".join(name(k) for k in path)


def _shapes(tree: Any) -> dict[str, tuple[int, ...]]:
    """``"params/detector/…/kernel" -> shape`` for every array of a pytree."""
    return {
        _path_name(path): tuple(getattr(leaf, "shape", ()))
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree)
    }


def _abstract(x: Any) -> Any:
    if isinstance(x, jax.ShapeDtypeStruct):
        return x
    sharding = getattr(x, "sharding", None)
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
