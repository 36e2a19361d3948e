"""Checkpoints with orbax: the train state plus a JSON record (data position, calibration, config).

Layout under ``<workdir>/checkpoints``: one folder per saved step, each with ``state/`` (the
TrainState arrays) and ``meta/`` (JSON). orbax writes a step into a temporary folder and renames
it only when every file is written, so a process killed during a save (``kill -9`` included) leaves
the previous steps intact; the half-written folder is ignored and removed by the next
:class:`Checkpointer` on the same directory.
"""

from __future__ import annotations

import logging
import pathlib
from collections.abc import Mapping
from typing import Any

import jax
import orbax.checkpoint as ocp

from transpose_jax.config import ConfigError

log = logging.getLogger(__name__)


class CheckpointMismatch(ConfigError):
    """A saved state whose tree or shapes differ from the networks it is restored into."""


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
        """Start saving ``state`` (a pytree of arrays) and ``meta`` (JSON-able) as ``step``."""
        self._manager.save(
            int(step),
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(dict(meta))
            ),
            force=True,
        )
        log.debug("checkpoint %d: save started in %s", step, self.directory)

    def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, dict[str, Any]]:
        """Read ``step`` (default: the newest) into the structure, dtypes and shardings given.

        Args:
          abstract_state: the state pytree or its ``jax.ShapeDtypeStruct`` leaves (with
            ``sharding`` set to place the restored arrays).
          step: which step; None for the newest.
        Returns:
          (state, meta).
        Raises:
          FileNotFoundError: no checkpoint (or not that step) in the directory.
          CheckpointMismatch: the saved state is not of ``abstract_state``'s networks (another
            model config), naming the first differing entries.
        """
        if step is None:
            step = self.latest_step()
        if step is None or step not in self._manager.all_steps():
            raise FileNotFoundError(
                f"no checkpoint{'' if step is None else f' at step {step}'} in {self.directory} "
                f"(steps present: {self.all_steps()})"
            )
        abstract = jax.tree.map(_abstract, abstract_state)
        self._check_shapes(step, abstract)
        try:
            out = self._manager.restore(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
                ),
            )
        except (ValueError, TypeError) as e:
            lines = [line.strip() for line in str(e).splitlines() if line.strip()]
            raise CheckpointMismatch(
                f"{self.directory}, step {step}: the saved state does not fit the networks of this "
                f"config ({'; '.join(lines[:4])})"
            ) from e
        return out.state, dict(out.meta)

    def _check_shapes(self, step: int, abstract: Any) -> None:
        """Compare the saved arrays' paths and shapes with ``abstract``'s before reading any."""
        try:
            saved = ocp.StandardCheckpointHandler().metadata(self.directory / str(step) / "state")
        except (OSError, ValueError):  # no metadata to compare with: orbax's restore checks
            return
        have, want = _shapes(saved), _shapes(abstract)
        problems = [f"{k}: not in the checkpoint" for k in sorted(set(want) - set(have))]
        problems += [f"{k}: saved, not in these networks" for k in sorted(set(have) - set(want))]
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
        """Block until the save in flight (if any) is on disk."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        """Finish the save in flight and release the manager."""
        self._manager.wait_until_finished()
        self._manager.close()


def _shapes(tree: Any) -> dict[str, tuple[int, ...]]:
    """``"params/detector/…/kernel" -> shape`` for every array of a pytree (dict keys, attribute
    names and sequence indices alike, so a saved tree and a live one compare)."""

    def name(key: Any) -> str:
        for attr in ("key", "name", "idx"):
            if hasattr(key, attr):
                return str(getattr(key, attr))
        return str(key)

    return {
        "/".join(name(k) for k in path): tuple(getattr(leaf, "shape", ()))
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree)
    }


def _abstract(x: Any) -> Any:
    if isinstance(x, jax.ShapeDtypeStruct):
        return x
    sharding = getattr(x, "sharding", None)
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
