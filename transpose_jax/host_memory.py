"""Host memory: keep the CPU runtime's freed buffers in the process instead of handing them back.

XLA's CPU runtime allocates every intermediate buffer of a step through ``malloc`` and frees it at
the end of the step. glibc gives large freed blocks back to the kernel (``munmap`` for blocks above
its mmap threshold, ``trim`` of a free heap top), so the next step page-faults the same working set
in again, zero-filled by the kernel: 137,813 minor faults and ≈ 0.2 s of system time per step of
TransPose-R101 at batch 2, 240×320 on one core of the project's machines (about 10 % of the step,
BENCHMARKS.md "Suite"). The PyTorch reference's step faults 2–6× less often there.

:func:`keep_freed_memory` sets glibc's ``M_MMAP_MAX`` to 0 (large blocks come from the heap, which
is reused) and ``M_TRIM_THRESHOLD`` to 2 GiB (a free heap top is kept): after the first step, a
step faults no page in. The process's resident memory then stays at its peak, which is what a
training process reaches every step anyway. Blocks larger than glibc's per-thread heap (64 MiB),
for example activations at batch 16 and 640×480, are still mapped per allocation.

The setting is process-wide and lasts until exit. Training applies it on CPU unless
``config.train.keep_host_memory`` is false; on other C libraries (macOS, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import logging

log = logging.getLogger(__name__)

#: glibc ``mallopt`` parameters (``<malloc.h>``).
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
#: Free heap top kept before glibc trims it (bytes; ``mallopt`` takes a C int).
TRIM_THRESHOLD_BYTES = 2**31 - 1


def keep_freed_memory() -> bool:
    """Make glibc keep freed blocks for reuse (``M_MMAP_MAX`` = 0, ``M_TRIM_THRESHOLD`` = 2 GiB).

    Returns:
      True when both settings took effect; False when the process's C library has no glibc
      ``mallopt`` (macOS, Windows) or refused a setting (musl's ``mallopt`` does nothing), in which
      case nothing changed.
    """
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):
        log.debug("host memory: no mallopt in this C library; freed memory is handed back")
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    if mallopt(M_MMAP_MAX, 0) != 1:
        log.debug("host memory: mallopt(M_MMAP_MAX) refused; freed memory is handed back")
        return False
    if mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) != 1:
        log.debug("host memory: mallopt(M_TRIM_THRESHOLD) refused")
        return False
    log.info("host memory: freed buffers stay in the process for the next step (glibc mallopt)")
    return True
