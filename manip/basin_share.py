"""Which share of a run's placements fall inside the policy's success basin, and what they gave.

A basin (:mod:`manip.basin`, ``basin.json``) is the fixed policy's success rate on a grid of base
poses around the oracle pose of one task on one layout. A run's episode stood at some pose when
the policy took over (``stages.follow.reached_pose``); in the oracle pose's frame that is an
offset ``(dx forward, dy left, dh)``. The placement is *inside the basin* when its nearest grid
cell succeeded (rate >= the file's ``success_threshold``) at the nearest measured heading and
the heading is within ``heading_tol_deg`` of that one; offsets beyond the grid are outside.

The basin was measured on one instance per cell; an episode's instance may name another fixture of
the same task (another drawer, another burner), whose oracle pose is used, so the basin is read as
the policy's tolerance in the target's own frame.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ovmm.world.geometry import wrap_angle

#: A cell is in the basin at this success rate or above (written into every ``basin.json``; a
#: basin without the field is read with it).
SUCCESS_THRESHOLD = 0.5
#: Half the 15-degree step of the turned basins: at +-15 degrees the door, microwave and stove
#: oracle cells already fail (``artifacts/policy/previous_v2/basin/*_turned``).
HEADING_TOL_DEG = 7.5


def load_basins(folder) -> dict[tuple[str, int], dict]:
    """Every ``basin.json`` under ``folder``, by (task, layout); a later file adds its headings."""
    basins: dict[tuple[str, int], dict] = {}
    paths = sorted(Path(folder).glob("**/basin.json"))
    if not paths:
        raise FileNotFoundError(f"{folder}: no basin.json below it (make them with `ovmm basin`)")
    for path in paths:
        data = json.loads(path.read_text())
        key = (data["task"], int(data["layout"]))
        if key in basins:
            basins[key] = {**basins[key], "headings": {**basins[key]["headings"], **data["headings"]}}
        else:
            basins[key] = data
    return basins


def oracle_frame_offset(pose: dict, oracle: dict) -> tuple[float, float, float]:
    """``pose`` in ``oracle``'s frame: (dx forward m, dy left m, dh rad wrapped to [-pi, pi))."""
    ex, ey = pose["x_m"] - oracle["x_m"], pose["y_m"] - oracle["y_m"]
    c, s = math.cos(oracle["heading_rad"]), math.sin(oracle["heading_rad"])
    return c * ex + s * ey, -s * ex + c * ey, wrap_angle(pose["heading_rad"] - oracle["heading_rad"])


def in_basin(basin: dict, dx_m: float, dy_m: float, dh_rad: float,
             heading_tol_deg: float = HEADING_TOL_DEG) -> bool:
    """Whether the offset's nearest cell at the nearest measured heading succeeded (module doc)."""
    headings = {float(k): v for k, v in basin["headings"].items()}
    dh_deg = math.degrees(dh_rad)
    nearest = min(headings, key=lambda h: abs(h - dh_deg))
    if abs(nearest - dh_deg) > heading_tol_deg:
        return False
    offsets = np.asarray(basin["offsets_m"])
    half = basin["spacing_m"] / 2
    lo, hi = offsets[0] - half, offsets[-1] + half
    if not (lo <= dx_m <= hi and lo <= dy_m <= hi):
        return False
    i, j = int(np.argmin(np.abs(offsets - dx_m))), int(np.argmin(np.abs(offsets - dy_m)))
    return headings[nearest]["success_rate"][i][j] >= basin.get("success_threshold", SUCCESS_THRESHOLD)


def _handoff(record: dict) -> tuple[dict, dict] | None:
    """(pose the policy started from, oracle pose), or None when the placement was never reached."""
    stages = record.get("stages", {})
    reached = stages.get("follow", {}).get("reached_pose")
    oracle = stages.get("place", {}).get("oracle_pose")
    if not stages.get("manip") or reached is None or oracle is None:
        return None
    return reached, oracle


def basin_shares(records: list[dict], basins: dict[tuple[str, int], dict],
                 heading_tol_deg: float = HEADING_TOL_DEG) -> dict[str, dict]:
    """Per task (and ``all``): episodes, handed over, inside the basin, and success inside / outside.

    ``share_in_basin`` is over all episodes (one that never reached its placement is outside);
    ``manip_sr_in`` / ``manip_sr_out`` are the policy's success among the handed-over episodes
    inside / outside. Episodes of a (task, layout) without a basin are counted in ``no_basin``.
    """
    rows: dict[str, dict] = {}
    for record in records:
        for name in (record["task"], "all"):
            row = rows.setdefault(name, {"episodes": 0, "handed_over": 0, "no_basin": 0, "in_basin": 0,
                                         "success_in": 0, "success_out": 0})
            row["episodes"] += 1
            handoff = _handoff(record)
            basin = basins.get((record["task"], int(record["layout"])))
            if basin is None:
                row["no_basin"] += 1
                continue
            if handoff is None:
                continue
            row["handed_over"] += 1
            inside = in_basin(basin, *oracle_frame_offset(*handoff), heading_tol_deg=heading_tol_deg)
            row["in_basin"] += inside
            row["success_in" if inside else "success_out"] += bool(record.get("manip_success"))
    for row in rows.values():
        judged = row["episodes"] - row["no_basin"]
        out = row["handed_over"] - row["in_basin"]
        row["share_in_basin"] = row["in_basin"] / judged if judged else None
        row["manip_sr_in"] = row["success_in"] / row["in_basin"] if row["in_basin"] else None
        row["manip_sr_out"] = row["success_out"] / out if out else None
    return rows
