"""One logging setup for every entry point."""

from __future__ import annotations

import logging

import jax

LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING,
          "error": logging.ERROR}  # fmt: skip


def setup_logging(verbosity: str = "info") -> logging.Logger:
    """Configure the ``transpose_jax`` logger at ``verbosity`` and log the JAX devices.

    Args:
      verbosity: one of ``debug``, ``info``, ``warning``, ``error`` (the ``--verbosity`` flag).
    Returns:
      The package logger.
    """
    if verbosity not in LEVELS:
        raise ValueError(f"--verbosity: {verbosity!r} is not one of {', '.join(LEVELS)}")
    # force: absl's first log call (orbax logs one on import) gives the root logger a plain handler
    # of its own, which would keep this format (and the timestamps) out of bin/train's log.
    logging.basicConfig(
        format="%(asctime)s %(levelname).1s %(name)s: %(message)s", datefmt="%H:%M:%S", force=True
    )
    logger = logging.getLogger("transpose_jax")
    logger.setLevel(LEVELS[verbosity])
    devices = jax.devices()
    logger.info(
        "JAX %s on %d device(s): %s", jax.__version__, len(devices),
        ", ".join(f"{d.platform}:{d.id}" for d in devices),
    )  # fmt: skip
    return logger
