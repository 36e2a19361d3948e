"""host_memory: with it, a large buffer freed and allocated again is not page-faulted in again.

Each case runs in its own interpreter, since the setting is process-wide: the same loop of
64 MiB allocations is measured with the C library's defaults (every allocation is mapped afresh
and faults all its pages in) and after ``keep_freed_memory()`` (the freed block is reused).
numpy asks the kernel for 2 MiB pages for large arrays, so an allocation mapped afresh faults at
least once per 2 MiB (4 KiB pages: once per 4 KiB).
"""

from __future__ import annotations

import json
import pathlib
import platform
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
MIB = 64
ROUNDS = 5
#: Faults of ROUNDS fresh mappings of MIB each, at least (one per 2 MiB page).
FRESH_FAULTS = ROUNDS * MIB // 2
PROGRAM = f"""
import json, resource, sys
import numpy as np
from transpose_jax import host_memory
applied = host_memory.keep_freed_memory() if sys.argv[1] == "keep" else None
held = int(sys.argv[2])  # this many MIB blocks live at once, then freed together
def step():
    blocks = [np.ones({MIB} * 2**20 // 8) for _ in range(held)]
    del blocks
step()  # allocated, written and freed once
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range({ROUNDS}):
    step()
after = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
print(json.dumps(dict(applied=applied, faults=after - before)))
"""

glibc_only = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
    reason="host_memory tunes glibc's malloc; this C library is not glibc",
)


def _faults(mode: str, held: int = 1) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", PROGRAM, mode, str(held)], cwd=REPO, capture_output=True, text=True,
        check=True, timeout=120,
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


@glibc_only
def test_default_malloc_faults_every_large_buffer_in_again() -> None:
    result = _faults("system")
    assert result["faults"] >= FRESH_FAULTS, result


@glibc_only
def test_keep_freed_memory_reuses_the_buffer() -> None:
    result = _faults("keep")
    assert result["applied"] is True
    assert result["faults"] < FRESH_FAULTS / 20, result


@glibc_only
def test_a_free_heap_top_above_two_gib_is_kept() -> None:
    """36 × 64 MiB (2.25 GiB) freed together leave a free heap top above the largest finite trim
    threshold (2 GiB, a C int): only trimming off keeps it (the paper shape's train step)."""
    result = _faults("keep", held=36)
    assert result["applied"] is True
    assert result["faults"] < 36 * FRESH_FAULTS / 20, result


def test_keep_freed_memory_is_a_no_op_without_mallopt(monkeypatch: pytest.MonkeyPatch) -> None:
    from transpose_jax import host_memory

    class NoMallopt:
        def __init__(self, name: object) -> None:
            pass

    monkeypatch.setattr(host_memory.ctypes, "CDLL", NoMallopt)
    assert host_memory.keep_freed_memory() is False


def test_a_refused_trim_threshold_sets_mmap_max_back(monkeypatch: pytest.MonkeyPatch) -> None:
    """False means nothing changed: an M_MMAP_MAX taken before a refused M_TRIM_THRESHOLD is set
    back to glibc's default."""
    from transpose_jax import host_memory

    calls = []

    class HalfMallopt:
        def __init__(self, name: object) -> None:
            self.mallopt = self

        def __call__(self, param: int, value: int) -> int:
            calls.append((param, value))
            return int(param == host_memory.M_MMAP_MAX)

    monkeypatch.setattr(host_memory.ctypes, "CDLL", HalfMallopt)
    assert host_memory.keep_freed_memory() is False
    assert calls == [
        (host_memory.M_MMAP_MAX, 0),
        (host_memory.M_TRIM_THRESHOLD, host_memory.TRIM_OFF),
        (host_memory.M_MMAP_MAX, host_memory.MMAP_MAX_DEFAULT),
    ]
