"""The order in which a process must load its libraries, in one call made by every entry point.

1. ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) before mujoco is imported: importing :mod:`ovmm`
   sets them (headless EGL unless the user chose a backend).
2. The text stack (sentence-transformers, which pulls in transformers and triton) before the
   first EGL rendering context: loading triton's LLVM after one exists crashes the process.
3. glibc's allocator told to keep freed blocks up to 32 MB in the heap (:func:`tune_allocator`):
   by default it hands every large tensor buffer back to the kernel when freed, and the next
   forward pass page-faults it in again.

Entry points (the CLI's commands, the episode workers, the data and evaluation jobs, the test
session, the benchmarks) call :func:`prepare_process` before they build an environment, instead
of importing modules for their side effects.
"""

from __future__ import annotations

import ctypes
import importlib  # this module is in the ovmm package: importing it has done step 1
import logging
import os
import sys

log = logging.getLogger(__name__)

#: glibc ``mallopt`` parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
#: Blocks up to this size come from the heap and are reused when freed (glibc's largest
#: allowed value; its default starts at 128 KiB). Larger ones are still mapped and unmapped.
MMAP_THRESHOLD_BYTES = 32 * 2**20
#: Free memory at the heap's top is returned to the kernel only beyond this.
TRIM_THRESHOLD_BYTES = 512 * 2**20
_allocator_tuned: bool | None = None


def tune_allocator() -> bool:
    """Keep freed tensor buffers of up to 32 MB for reuse instead of returning them to the kernel.

    Why: with glibc's defaults every block over 128 KiB is mapped fresh and unmapped when freed,
    so a no-grad forward pass page-faults its multi-megabyte intermediate buffers in again on
    every call (Point-BERT over eight point subsets, one core: ``docs/experiments.md``, session
    21). Results are bit for bit the same; a process keeps up to ``TRIM_THRESHOLD_BYTES`` of
    freed heap. Linux with glibc only (elsewhere a no-op returning False); ``OVMM_TUNE_MALLOC=0``
    keeps the defaults. Returns whether the allocator is tuned; idempotent.
    """
    global _allocator_tuned
    if _allocator_tuned is not None:
        return _allocator_tuned
    _allocator_tuned = False
    if os.environ.get("OVMM_TUNE_MALLOC", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        log.debug("no glibc mallopt: the allocator keeps its defaults")
        return False
    _allocator_tuned = (mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
                        and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1)
    return _allocator_tuned


def prepare_process(text: bool = True) -> None:
    """Load what must come before the first render; ``text=False`` for processes that embed no text.

    Idempotent and cheap after the first call.
    """
    tune_allocator()
    if text:
        importlib.import_module("ovmm.text")
