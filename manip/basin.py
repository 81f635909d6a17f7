"""Success basins: the bc-transformer's success rate on a grid of base poses around the oracle pose.

Cell ``(dx, dy)`` at heading offset ``dh`` starts the base at the oracle pose moved by ``dx``
forward and ``dy`` left in the oracle pose's own frame and turned by ``dh``; every cell runs the
same ``episodes_per_cell`` instances (drawn from ``default_rng([seed, task index, layout, k])``),
so cells differ only in the start pose. Offsets run from ``-extent_m`` to ``+extent_m`` in steps
of ``spacing_m``.

Outputs in ``out_dir``: ``basin.json`` (grid, per-cell results, basin widths) and one heatmap per
heading, ``basin.png`` for ``dh = 0`` and ``basin_h<deg>.png`` for the others. In the heatmaps
forward (+x, towards the fixture) is up and left (+y) is left; red is 0 % and green 100 %
success, the oracle cell is outlined and a cross marks cells whose start pose already touches
the kitchen.

Basin width (per heading): the length of the run of successful cells (rate >= 0.5) through the
cell nearest the oracle pose, along x at ``dy = 0`` and along y at ``dx = 0``, counting each cell
as ``spacing_m`` wide (0 when that cell fails).
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import cv2
import numpy as np

from manip.basin_share import SUCCESS_THRESHOLD
from manip.bc.evaluate import run_policy_episode
from ovmm.world.env import make_env
from ovmm.world.geometry import BasePose
from ovmm.world.tasks import TASKS, get_task

log = logging.getLogger(__name__)

CELL_PX = 56
MARGIN_PX = 70


def grid_offsets_m(spacing_m: float, extent_m: float) -> np.ndarray:
    """Offsets from ``-extent_m`` to ``+extent_m`` in steps of ``spacing_m``."""
    n = int(round(2 * extent_m / spacing_m))
    return np.round(-extent_m + spacing_m * np.arange(n + 1), 6)


def offset_pose(oracle: BasePose, dx_m: float, dy_m: float, dh_rad: float) -> BasePose:
    """The oracle pose moved by ``(dx, dy)`` in its own frame and turned by ``dh``."""
    c, s = math.cos(oracle.heading_rad), math.sin(oracle.heading_rad)
    return BasePose.from_array([oracle.x_m + c * dx_m - s * dy_m, oracle.y_m + s * dx_m + c * dy_m,
                                oracle.heading_rad + dh_rad])


def basin_width_m(rate: np.ndarray, spacing_m: float, axis: int, centre: tuple[int, int]) -> float:
    """Width of the successful run through ``centre`` along ``axis`` (0: x, 1: y) of a (x, y) rate grid."""
    line = rate[:, centre[1]] if axis == 0 else rate[centre[0], :]
    c = centre[axis]
    if line[c] < SUCCESS_THRESHOLD:
        return 0.0
    lo, hi = c, c
    while lo > 0 and line[lo - 1] >= SUCCESS_THRESHOLD:
        lo -= 1
    while hi < len(line) - 1 and line[hi + 1] >= SUCCESS_THRESHOLD:
        hi += 1
    return round((hi - lo + 1) * spacing_m, 6)


def draw_heatmap(rate: np.ndarray, contacts: np.ndarray, offsets_m: np.ndarray, title: str, path) -> None:
    """Write a heatmap of an (x, y) rate grid: +x up, +y left (see the module doc)."""
    n = len(offsets_m)
    size = (MARGIN_PX + n * CELL_PX + 20, MARGIN_PX + n * CELL_PX + 20)
    img = np.full((*size, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    centre = int(np.argmin(np.abs(offsets_m)))
    for i in range(n):  # i: x index, drawn bottom to top
        for j in range(n):  # j: y index, drawn right to left
            r = float(rate[i, j])
            top, left = MARGIN_PX + (n - 1 - i) * CELL_PX, MARGIN_PX + (n - 1 - j) * CELL_PX
            colour = (int(60 + 40 * r), int(60 + 170 * r), int(220 * (1 - r) + 30))  # BGR red -> green
            cv2.rectangle(img, (left, top), (left + CELL_PX - 2, top + CELL_PX - 2), colour, -1)
            cv2.putText(img, f"{r:.0%}", (left + 6, top + CELL_PX // 2 + 5), font, 0.4, (0, 0, 0), 1)
            if contacts[i, j]:
                cv2.line(img, (left + 4, top + 4), (left + CELL_PX - 6, top + CELL_PX - 6), (0, 0, 0), 1)
                cv2.line(img, (left + CELL_PX - 6, top + 4), (left + 4, top + CELL_PX - 6), (0, 0, 0), 1)
            if i == centre and j == centre:
                cv2.rectangle(img, (left, top), (left + CELL_PX - 2, top + CELL_PX - 2), (0, 0, 0), 3)
    for k, v in enumerate(offsets_m):
        y_px = MARGIN_PX + (n - 1 - k) * CELL_PX + CELL_PX // 2 + 4
        cv2.putText(img, f"{v:+.2f}", (8, y_px), font, 0.38, (0, 0, 0), 1)
        x_px = MARGIN_PX + (n - 1 - k) * CELL_PX + 6
        cv2.putText(img, f"{v:+.2f}", (x_px, MARGIN_PX - 8), font, 0.38, (0, 0, 0), 1)
    cv2.putText(img, title, (8, 18), font, 0.45, (0, 0, 0), 1)
    cv2.putText(img, "rows: dx (m, up = forward)  cols: dy (m, left = +y)", (8, 38), font, 0.38,
                (0, 0, 0), 1)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


def basin(task: str, layout: int, checkpoint, out_dir, spacing_m: float = 0.1, extent_m: float = 0.4,
          headings_deg=(-15, 0, 15), episodes_per_cell: int = 1, seed: int = 0, policy=None,
          progress: bool = False) -> dict:
    """Measure the policy's success basin around the oracle pose; writes basin.json and heatmaps.

    Args:
        task: task name.
        layout: kitchen layout id.
        checkpoint: bc-transformer checkpoint.
        out_dir: output folder.
        spacing_m: grid spacing in x and y (oracle frame).
        extent_m: the grid spans ``-extent_m .. +extent_m`` in x and y.
        headings_deg: heading offsets, degrees.
        episodes_per_cell: episodes (distinct instances, the same in every cell) per cell.
        seed: instance seed.
        policy: an already loaded policy (``checkpoint`` is then only recorded).
        progress: print one line per heading.

    Returns:
        The content of ``basin.json``.
    """
    from manip.policies import make_policy

    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {sorted(TASKS)}")
    policy = policy or make_policy("bc_transformer", checkpoint=checkpoint)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    offsets = grid_offsets_m(spacing_m, extent_m)
    centre = int(np.argmin(np.abs(offsets)))
    env = make_env(layout, 0)
    t = get_task(task, env.kitchen)
    instances = [t.sample(np.random.default_rng([seed, sorted(TASKS).index(task), layout, k]), "train")
                 for k in range(episodes_per_cell)]
    t0 = time.time()
    maps = {}
    cells = []
    for dh in headings_deg:
        rate = np.zeros((len(offsets), len(offsets)))
        contacts = np.zeros_like(rate, dtype=bool)
        for i, dx in enumerate(offsets):
            for j, dy in enumerate(offsets):
                results = []
                for inst in instances:
                    oracle = t.oracle_pose(t.target_fixture(inst), inst.target_role)
                    pose = offset_pose(oracle, float(dx), float(dy), math.radians(dh))
                    results.append(run_policy_episode(env, t, inst, policy, pose))
                rate[i, j] = np.mean([r["success"] for r in results])
                contacts[i, j] = any(r["start_contacts"] for r in results)
                cells.append({"dx_m": float(dx), "dy_m": float(dy), "dh_deg": float(dh),
                              "success_rate": float(rate[i, j]), "start_contacts": bool(contacts[i, j]),
                              "mean_steps": float(np.mean([r["steps"] for r in results]))})
        name = "basin.png" if dh == 0 else f"basin_h{dh:+g}.png"
        draw_heatmap(rate, contacts, offsets, f"{task} layout {layout} heading {dh:+g} deg", out_dir / name)
        maps[str(dh)] = {"image": name, "success_rate": rate.tolist(), "start_contacts": contacts.tolist(),
                         "width_x_m": basin_width_m(rate, spacing_m, 0, (centre, centre)),
                         "width_y_m": basin_width_m(rate, spacing_m, 1, (centre, centre)),
                         "mean_success": float(rate.mean())}
        if progress:
            log.info(json.dumps({"dh_deg": dh, **{k: v for k, v in maps[str(dh)].items()
                                                    if k.startswith(("width", "mean"))}}))
    env.close()
    out = {"task": task, "layout": layout, "checkpoint": str(checkpoint), "seed": seed,
           "spacing_m": spacing_m, "extent_m": extent_m, "offsets_m": offsets.tolist(),
           "headings_deg": list(headings_deg), "episodes_per_cell": episodes_per_cell,
           "instructions": [inst.instruction for inst in instances],
           "grid_index": "success_rate[i][j]: dx = offsets_m[i] (forward), dy = offsets_m[j] (left)",
           "success_threshold": SUCCESS_THRESHOLD, "headings": maps, "cells": cells,
           "elapsed_s": round(time.time() - t0, 1)}
    (out_dir / "basin.json").write_text(json.dumps(out, indent=2))
    return out
