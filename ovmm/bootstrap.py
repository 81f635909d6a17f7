"""The order in which a process must load its libraries, in one call made by every entry point.

1. ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) before mujoco is imported: importing :mod:`ovmm`
   sets them (headless EGL unless the user chose a backend).
2. The text stack (sentence-transformers, which pulls in transformers and triton) before the
   first EGL rendering context: loading triton's LLVM after one exists crashes the process.

Entry points (the CLI's commands, the episode workers, the data and evaluation jobs, the test
session, the benchmarks) call :func:`prepare_process` before they build an environment, instead
of importing modules for their side effects.
"""

from __future__ import annotations

import importlib  # this module is in the ovmm package: importing it has done step 1


def prepare_process(text: bool = True) -> None:
    """Load what must come before the first render; ``text=False`` for processes that embed no text.

    Idempotent and cheap after the first call.
    """
    if text:
        importlib.import_module("ovmm.text")
