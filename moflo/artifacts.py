"""The trained placer checkpoints shipped in ``artifacts/moflo/``, chosen by placer type and task.

A scenario that names a learned placer without a checkpoint gets the shipped one, so
``--set placer.type=n2m`` works on any scenario: MoFlo and the velocity-flow head use the
disambiguation model for the drawer disambiguation tasks and the main model otherwise; N2M is
per task (the three-drawer task, never trained on, uses the two-drawer model).
"""

from __future__ import annotations

from pathlib import Path

ARTIFACT_DIR = Path(__file__).resolve().parents[1] / "artifacts" / "moflo"
DISAMBIG_TASKS = ("close_drawer_disambig", "close_drawer_disambig_three")
_N2M_FALLBACK = {"close_drawer_disambig_three": "close_drawer_disambig"}


def default_checkpoint(placer_type: str, task_name: str) -> str | None:
    """Path of the shipped checkpoint for a learned placer on a task, or None if none is shipped."""
    if placer_type == "moflo":
        name = "disambig.pt" if task_name in DISAMBIG_TASKS else "main.pt"
    elif placer_type == "n2m":
        name = f"n2m_{_N2M_FALLBACK.get(task_name, task_name)}.pt"
    elif placer_type in ("regression", "velocity_flow", "score_only"):
        name = f"{placer_type}.pt"
    else:
        return None
    path = ARTIFACT_DIR / name
    return str(path) if path.is_file() else None
