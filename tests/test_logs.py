"""transpose_jax/logs.py: one log format for every entry point."""

from __future__ import annotations

import pathlib
import re
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_log_lines_carry_the_time_after_orbax_is_imported():
    """Importing orbax (as bin/train does) makes absl give the root logger a plain handler of its
    own; setup_logging still puts its format on the lines: time, level letter, logger name."""
    code = (
        "import logging, orbax.checkpoint\n"
        "from transpose_jax import logs\n"
        "logs.setup_logging('info')\n"
        "logging.getLogger('transpose_jax.probe').info('hello %d', 7)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert re.search(r"^\d\d:\d\d:\d\d I transpose_jax\.probe: hello 7$", out.stderr, re.M), (
        out.stderr
    )
    assert "INFO:transpose_jax" not in out.stderr
