"""Process-wide settings that make CPU inference faster: opt-in, explicit, and reversible by a new process.

Plain inference allocates the same large blocks again and again: the ``(N, N)`` attention and compatibility
matrices of PointDSC (16 MB at 2000 correspondences), the distance blocks of feature matching, the per-offset
messages of the sparse convolutions. glibc serves every block above its mmap threshold (128 KiB at start, raised
adaptively by frees up to 32 MiB) with a fresh ``mmap`` and unmaps it on ``free``, so every pass touches new pages
and pays a page fault per 4 KiB. Under a hypervisor those faults are dear, and with two threads they serialise on
the process's memory map: on this project's 2-core machines they are why torch's second thread buys little.

:func:`tune_malloc` raises the mmap threshold to glibc's maximum and keeps freed memory in the heap, so the blocks
are reused without faults. The cost is resident memory: a process keeps (up to ``trim_threshold``) the peak heap it
once reached instead of returning it to the system. Nothing changes numerically.

The command line (``pcr-tta``), the demo, the examples, ``experiments/pretrained_eval.py`` and
``benchmarks/bench_vs_ransac.py`` call it; library calls such as
:func:`pcr_tta.pretrained` never change process state on their own. Equivalent without code:
``MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=1073741824`` in the environment.
"""

from __future__ import annotations

import ctypes
import os
import sys

__all__ = ["tune_malloc", "MALLOC_ENV"]

#: glibc's environment variables for the same two settings; when either is set, :func:`tune_malloc` leaves the
#: user's choice alone.
MALLOC_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")

# mallopt parameter numbers, from glibc's <malloc.h>.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: glibc refuses a larger mmap threshold on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX = 4 MiB x sizeof(long)).
_MAX_MMAP_THRESHOLD = 32 * 1024 * 1024


def tune_malloc(*, mmap_threshold: int = _MAX_MMAP_THRESHOLD, trim_threshold: int = 1 << 30) -> bool:
    """Keep large freed blocks in the heap for reuse (glibc ``mallopt``); a no-op elsewhere.

    Args:
        mmap_threshold: bytes; blocks at least this large get their own ``mmap`` (and fresh pages every time).
            At most 32 MiB (glibc's limit on 64-bit).
        trim_threshold: bytes of free memory at the top of the heap that glibc keeps instead of returning it to
            the system (at most ``2**31 - 1``, mallopt's ``int``; larger values are set to that).

    Returns:
        ``True`` if the settings were applied; ``False`` on a C library without ``mallopt`` (macOS, Windows,
        musl's stub), when glibc refuses a value, or when one of :data:`MALLOC_ENV` is set (the user's setting
        wins).

    Raises:
        ValueError: a threshold that is not a positive integer, or ``mmap_threshold`` above 32 MiB.
    """
    for name, value in (("mmap_threshold", mmap_threshold), ("trim_threshold", trim_threshold)):
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"{name} must be a positive integer number of bytes, got {value!r}")
    if mmap_threshold > _MAX_MMAP_THRESHOLD:
        raise ValueError(f"mmap_threshold must be at most {_MAX_MMAP_THRESHOLD} bytes (glibc's limit), "
                         f"got {mmap_threshold}")
    if not sys.platform.startswith("linux") or any(v in os.environ for v in MALLOC_ENV):
        return False
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    # Setting either threshold turns off glibc's adaptive thresholds, so both are set explicitly.
    ok = mallopt(_M_MMAP_THRESHOLD, mmap_threshold) == 1
    ok = mallopt(_M_TRIM_THRESHOLD, min(trim_threshold, 2**31 - 1)) == 1 and ok
    return ok
