"""The rollouts file: one JSON line per run of the fixed policy from a start pose, and its readers.

Written by ``ovmm data rollouts`` (:mod:`manip.rollouts`), read by the placers' training
(:mod:`moflo.outcomes`): a leaf module, so that reading a file does not import the policy or the
simulator. A row holds ``task``, ``layout``, ``target`` (fixture name), ``offset_index`` (0 = the
oracle pose itself), ``box`` (``oracle``, ``wide``, ``near`` or ``sampler``; absent in files
written before it, where offset 0 meant the oracle), the start pose and ``success``.
"""

from __future__ import annotations

import json
from pathlib import Path


def rollout_key(row: dict) -> tuple:
    """What identifies a rollout in a file: (task, layout, target, offset index)."""
    return row["task"], row["layout"], row["target"], row["offset_index"]


def read_rollouts(path: str | Path) -> list[dict]:
    """The rows of a rollouts file (a truncated last line, from a killed run, is dropped)."""
    path = Path(path)
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return rows


def is_oracle_row(row: dict) -> bool:
    """Whether a rollout started at the oracle pose itself (rows before the ``box`` field: offset 0)."""
    return row.get("box", "oracle" if row["offset_index"] == 0 else "wide") == "oracle"


def oracle_outcomes(rows: list[dict]) -> dict[tuple[str, int, str], bool]:
    """(task, layout, target) -> whether the policy succeeds from the oracle pose itself.

    With several oracle rollouts of one target (files of different seeds) it is the majority;
    a tie counts as success.
    """
    votes: dict[tuple[str, int, str], list[bool]] = {}
    for r in rows:
        if is_oracle_row(r):
            votes.setdefault((r["task"], r["layout"], r["target"]), []).append(bool(r["success"]))
    return {k: 2 * sum(v) >= len(v) for k, v in votes.items()}
