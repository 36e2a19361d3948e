"""Shared fixtures: the real data samples beside the clone, and deterministic seeds.

The suite is compile-bound, so XLA's CPU backend compiles at LLVM's lowest optimisation level
here (before any test imports JAX): two detector tests took 58 s instead of 103 s. XLA's own
graph passes (fusion included) still run; only the machine code is less optimised. Fusions are
emitted by XLA's elemental IR emitters rather than its MLIR fusion emitters: the tiny config's
train step then compiles in 8-11 s instead of 15-18 s, and runs as fast (0.078 against 0.082 s,
the same loss).
"""

from __future__ import annotations

import importlib.util
import logging
import os
import pathlib

import pytest

FAST_COMPILE = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
for _flag in FAST_COMPILE:
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flag}".strip()

SHARED_DATA = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data"


#: CI (``.ci/run``, CI=true) provides the real samples and torch: there their absence fails the
#: tests that need them instead of skipping them, so a broken CI set-up cannot pass green.
IN_CI = os.environ.get("CI", "").lower() == "true"


def pytest_sessionstart(session: pytest.Session) -> None:
    if IN_CI and importlib.util.find_spec("torch") is None:
        raise pytest.UsageError("CI=true: torch is not installed (.ci/run installs its CPU build)")


@pytest.fixture(autouse=True)
def _no_log_handler_left_on_a_closed_stream():
    """The bin/* mains call ``logs.setup_logging``, whose ``logging.basicConfig`` gives the root
    logger a handler on the test's captured stderr. Left there, every later test's log record
    printed a '--- Logging error ---' traceback (the capture closed) into failure reports."""
    root = logging.getLogger()
    before = set(root.handlers)
    yield
    for handler in list(root.handlers):
        if type(handler) is logging.StreamHandler and handler not in before:
            root.removeHandler(handler)


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    """Path to ``../shared/data`` (real dataset samples); skips when absent, fails under CI."""
    if not SHARED_DATA.is_dir():
        message = f"real data samples not found at {SHARED_DATA} (CI provides them)"
        if IN_CI:
            pytest.fail(f"CI=true: {message}")
        pytest.skip(message)
    return SHARED_DATA


@pytest.fixture(scope="session")
def exif_jpeg():
    """``write(path, bgr, orientation, order="II")``: a JPEG of ``bgr`` with an APP1 Exif
    segment whose IFD0 holds an unrelated entry, then the Orientation one, in little- ("II") or
    big-endian ("MM") TIFF order."""
    import cv2

    def write(path, bgr, orientation, order="II"):
        endian = {"II": "little", "MM": "big"}[order]

        def u(value, n):
            return value.to_bytes(n, endian)

        header = order.encode() + u(42, 2) + u(8, 4)  # the IFD follows the 8-byte header
        entries = [(0x010F, 2, 1, u(0, 4)), (0x0112, 3, 1, u(orientation, 2) + bytes(2))]
        ifd = u(len(entries), 2) + b"".join(
            u(tag, 2) + u(kind, 2) + u(count, 4) + value for tag, kind, count, value in entries
        )
        body = b"Exif\0\0" + header + ifd + u(0, 4)
        jpeg = cv2.imencode(".jpg", bgr)[1].tobytes()
        app1 = b"\xff\xe1" + (len(body) + 2).to_bytes(2, "big") + body
        path.write_bytes(jpeg[:2] + app1 + jpeg[2:])

    return write
