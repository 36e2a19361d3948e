"""Host memory: keep the CPU runtime's freed buffers in the process instead of handing them back.

XLA's CPU runtime allocates every intermediate buffer of a step through ``malloc`` and frees it at
the end of the step. glibc gives large freed blocks back to the kernel (``munmap`` for blocks above
its mmap threshold, ``trim`` of a free heap top), so the next step page-faults the same working set
in again, zero-filled by the kernel: 137,813 minor faults and ≈ 0.2 s of system time per step of
TransPose-R101 at batch 2, 240×320 on one core of the project's machines (about 10 % of the step,
BENCHMARKS.md "Suite"). The PyTorch reference's step faults 2–6× less often there.

:func:`keep_freed_memory` sets glibc's ``M_MMAP_MAX`` to 0 (large blocks come from the heap, which
is reused) and ``M_TRIM_THRESHOLD`` to −1 (glibc never trims the free heap top): after the first
step, a step faults no page in. A finite threshold is not enough: mallopt takes a C int, so the
largest is 2 GiB, and the paper's train step (batch 2, 640×480) frees more than that at its end —
with 2 GiB, 564,382 faults and 1.3–2.4 s of system time a step of ~11 s where its buffers' order
left a free top above it, against 2–7 with trimming off (BENCHMARKS.md "Suite"). The process's
resident memory then stays at its peak, which is what a training process reaches every step
anyway.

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
#: ``M_TRIM_THRESHOLD`` value that turns trimming of the free heap top off (glibc's ``mallopt``).
TRIM_OFF = -1
#: glibc's default ``M_MMAP_MAX`` (``DEFAULT_MMAP_MAX`` in malloc.c), restored when the trim
#: threshold is refused after it.
MMAP_MAX_DEFAULT = 65536


def keep_freed_memory() -> bool:
    """Make glibc keep freed blocks for reuse (``M_MMAP_MAX`` = 0, ``M_TRIM_THRESHOLD`` = −1: off).

    Returns:
      True when both settings took effect; False when the process's C library has no glibc
      ``mallopt`` (macOS, Windows) or refused a setting (musl's ``mallopt`` does nothing), in which
      case nothing changed: an ``M_MMAP_MAX`` taken before a refused ``M_TRIM_THRESHOLD`` is set
      back to glibc's default (:data:`MMAP_MAX_DEFAULT`; ``mallopt`` cannot read a setting, so a
      ``MALLOC_MMAP_MAX_`` from the environment is not restored).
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
    if mallopt(M_TRIM_THRESHOLD, TRIM_OFF) != 1:
        mallopt(M_MMAP_MAX, MMAP_MAX_DEFAULT)
        log.debug("host memory: mallopt(M_TRIM_THRESHOLD) refused; M_MMAP_MAX set back")
        return False
    log.info("host memory: freed buffers stay in the process for the next step (glibc mallopt)")
    return True
