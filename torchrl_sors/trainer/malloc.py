"""Keep freed memory in the process heap, so that large short-lived tensors do not page-fault.

PyTorch's CPU allocator hands every tensor to the C library's ``malloc``. glibc serves requests
above its mmap threshold (128 KiB at first, adapting up to 32 MiB) with fresh ``mmap`` pages and
gives them back on ``free``, so each new multi-megabyte activation of a reward SGD step is first
touched page by page. On the project's 2-core VM such a first touch costs about 0.28 ms per MB
(20 MB: 6.9 ms to allocate and fill against 1.2 ms to refill), and a whole-batch reward step
allocates a few hundred MB. :func:`keep_freed_memory` raises the mmap and trim thresholds with
``mallopt`` so that freed blocks stay mapped and are reused. PyTorch has no caching CPU allocator
of its own to turn on instead, hence this small hand-written knob.

Process-wide and idempotent. Allocations above ``mmap_threshold`` (the replay storage) are still
mapped and unmapped as usual; at most ``trim_threshold`` of free heap is kept resident.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_MIB = 1 << 20


@functools.cache
def _libc():
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        return libc if hasattr(libc, "mallopt") else None
    except OSError:
        return None


def keep_freed_memory(*, mmap_threshold_mib: int = 256, trim_threshold_mib: int = 1024) -> bool:
    """Sets glibc's mmap threshold and trim threshold (in MiB); returns whether they were applied.

    Returns ``False`` without changing anything where the C library has no ``mallopt`` (not glibc).

    Examples:
        >>> from torchrl_sors.trainer.malloc import keep_freed_memory
        >>> keep_freed_memory() in (True, False)
        True
    """
    for name, value in (("mmap_threshold_mib", mmap_threshold_mib), ("trim_threshold_mib", trim_threshold_mib)):
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 2047:
            raise ValueError(f"keep_freed_memory: {name}={value!r} must be an integer in [1, 2047].")
    libc = _libc()
    if libc is None:
        return False
    ok = libc.mallopt(_M_MMAP_THRESHOLD, mmap_threshold_mib * _MIB)
    ok &= libc.mallopt(_M_TRIM_THRESHOLD, trim_threshold_mib * _MIB)
    ok &= libc.mallopt(_M_TOP_PAD, 64 * _MIB)
    return bool(ok)
