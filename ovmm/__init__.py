"""ovmm: open-vocabulary mobile-manipulation episodes in procedural MuJoCo kitchens."""

import os

# Headless rendering unless the user chose a backend; must be set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

__version__ = "0.1.0"
