"""Allocator settings for the streaming commands (``arcs process``, the
``arcs batch`` workers).

Every streaming window allocates and frees arrays of tens of MB (beams,
survey points, path coordinates).  By default glibc hands each of those
back to the system (``munmap``, heap trimming) and numpy asks the kernel
for transparent huge pages on them, so the next window's arrays start from
fresh pages again: on a virtual machine every fresh page is a fault that
may reach the host.  Keeping freed memory in the process for reuse
(``M_TRIM_THRESHOLD``, ``M_TOP_PAD``, ``M_MMAP_THRESHOLD``) and small pages
cut the system time of the 10-minute benchmark drive from about 3.5 s to
2 s and its wall time by about 15 % (three interleaved runs each), with
peak RSS unchanged within 3 %: what the process frees stays mapped, but the
analyser's ``malloc_trim`` between structures still returns it.

``ARCS_ALLOCATOR=default`` in the environment leaves both alone.  A library
caller decides for itself: nothing here runs on import.
"""

from __future__ import annotations

import ctypes
import logging
import os

__all__ = ["tune_for_streaming"]

log = logging.getLogger(__name__)

# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3

_DONE = False


def tune_for_streaming() -> bool:
    """Apply the settings once per process; False where they do not apply
    (not glibc, ``ARCS_ALLOCATOR=default``)."""
    global _DONE
    if _DONE:
        return True
    if os.environ.get("ARCS_ALLOCATOR", "").strip().lower() == "default":
        return False
    try:
        import numpy as np

        np._core.multiarray._set_madvise_hugepage(False)
    except AttributeError:          # another numpy layout: keep its default
        pass
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    ok = (mallopt(_M_MMAP_THRESHOLD, 32 << 20) == 1)       # glibc's upper limit
    ok &= (mallopt(_M_TRIM_THRESHOLD, 1 << 30) == 1)
    ok &= (mallopt(_M_TOP_PAD, 256 << 20) == 1)
    if not ok:
        log.debug("mallopt refused a streaming setting")
    _DONE = True
    return ok
