"""Keep freed heap memory in the process, so each chunk reuses the last chunk's buffers.

A chunk on CPU allocates and frees full-resolution tensors and arrays of 3-20 MB many
times (the stacked views of five frames). glibc's malloc serves blocks that large with
``mmap`` and returns them to the kernel when they are freed, or trims them off the heap's
top, so the next chunk page-faults and zeroes the same memory again. Raising the mmap
threshold to its maximum (32 MiB on 64-bit glibc) and the trim threshold to 1 GiB keeps
that memory in the heap for reuse: ``bench/chunk_latency.py`` runs 10-35 % faster on the
2-core machine (``docs/results.md``). The cost: the process's resident memory stays near
its peak instead of shrinking between chunks.

Process-wide and idempotent. Where the user set glibc's own variables
(``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``) their choice stands; off glibc
(macOS, musl) nothing is changed.
"""

import ctypes
import os
import sys

M_TRIM_THRESHOLD = -1
"""glibc ``mallopt`` parameter: free heap top kept before it is returned to the kernel."""
M_MMAP_THRESHOLD = -3
"""glibc ``mallopt`` parameter: smallest request served by its own ``mmap``."""
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024
"""The largest mmap threshold glibc accepts on 64-bit (``HEAP_MAX_SIZE / 2``)."""
TRIM_THRESHOLD_BYTES = 1024 ** 3
"""Free heap kept for reuse: more than a chunk's working set at batch 8."""
USER_VARIABLES = ('MALLOC_MMAP_THRESHOLD_', 'MALLOC_TRIM_THRESHOLD_')
"""glibc's environment variables for the same thresholds (a user's setting wins)."""


def keep_freed_memory() -> bool:
    """Set glibc's mmap and trim thresholds; return whether this call set them.

    False where the platform is not Linux, the C library has no ``mallopt`` or refuses
    the values, or the user set one of :data:`USER_VARIABLES`.
    """
    if not sys.platform.startswith('linux') or any(name in os.environ
                                                   for name in USER_VARIABLES):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return (mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
            and mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1)
