"""ovmm: open-vocabulary mobile-manipulation episodes in procedural MuJoCo kitchens."""

import logging
import os

# Headless rendering unless the user chose a backend; must be set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
# The shipped text encoder loads from the package's own files: no hub, no per-load progress bar.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")  # quiet by default

#: robosuite messages about optional parts this harness does not use, printed on every import.
_ROBOSUITE_NOISE = ("private macro file", "setup_macros.py", "robosuite_models", "mink-based whole-body IK")


def _robosuite_filter(record: logging.LogRecord) -> bool:
    """Keep robosuite's warnings and errors, less its notes on optional parts; drop its info lines."""
    if record.levelno < logging.WARNING:
        return False
    message = record.getMessage()
    return not any(n in message for n in _ROBOSUITE_NOISE)


def verbose() -> None:
    """Let the libraries speak: robosuite's notes and info lines, hub progress bars (``--verbose``).

    Also for worker processes started afterwards (they inherit ``OVMM_VERBOSE``).
    """
    os.environ["OVMM_VERBOSE"] = "1"
    os.environ["HF_HUB_DISABLE_PROGRESS_BARS"] = "0"
    logging.getLogger("robosuite_logs").removeFilter(_robosuite_filter)


# The filter sits on robosuite's logger before robosuite creates its handler, so it holds from the
# first message (robosuite logs during its own import).
if os.environ.get("OVMM_VERBOSE") == "1":
    os.environ["HF_HUB_DISABLE_PROGRESS_BARS"] = "0"
else:
    logging.getLogger("robosuite_logs").addFilter(_robosuite_filter)

__version__ = "0.1.0"
