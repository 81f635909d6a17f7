"""Scene reports of a (task, layout, style) kitchen.

A labelled top-down floor plan, the ego frame at the oracle pose, the occupancy map and a JSON
description.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from ovmm.world.env import ROBOT_FOOTPRINT, make_env
from ovmm.world.geometry import BasePose
from ovmm.world.kitchen import Kitchen
from ovmm.world.tasks import get_task

_TYPE_BGR = {"drawer": (60, 160, 230), "door": (80, 200, 120), "microwave": (200, 120, 60),
             "stove": (40, 40, 200), "sink": (200, 200, 60), "object": (160, 80, 160)}
_PX_PER_M = 120


def _to_px(kitchen: Kitchen, x_m: float, y_m: float) -> tuple[int, int]:
    # Image rows grow downward, world y upward.
    return int(round(x_m * _PX_PER_M)) + 20, int(round((kitchen.room_m[1] - y_m) * _PX_PER_M)) + 20


def draw_pose(img: np.ndarray, kitchen: Kitchen, pose: BasePose, bgr, label: str = "") -> None:
    """Footprint outline and heading arrow of a base pose on a top-down image."""
    corners = ROBOT_FOOTPRINT.corners_world(pose)
    pts = np.array([_to_px(kitchen, x, y) for x, y in corners], dtype=np.int32)
    cv2.polylines(img, [pts], True, bgr, 2)
    tip = (pose.x_m + 0.45 * math.cos(pose.heading_rad), pose.y_m + 0.45 * math.sin(pose.heading_rad))
    cv2.arrowedLine(img, _to_px(kitchen, pose.x_m, pose.y_m), _to_px(kitchen, *tip), bgr, 2,
                    tipLength=0.3)
    if label:
        cv2.putText(img, label, _to_px(kitchen, pose.x_m + 0.1, pose.y_m - 0.3),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, bgr, 1, cv2.LINE_AA)


def topdown_image(kitchen: Kitchen, poses: dict[str, BasePose] | None = None,
                  highlight: str = "") -> np.ndarray:
    """Floor plan: static kitchen in grey, fixtures coloured by type and labelled, poses drawn."""
    w = int(kitchen.room_m[0] * _PX_PER_M) + 40
    h = int(kitchen.room_m[1] * _PX_PER_M) + 40
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    for cx, cy, hx, hy, yaw in kitchen.static_boxes:
        c, s = math.cos(yaw), math.sin(yaw)
        corners = [(cx + c * ax - s * ay, cy + s * ax + c * ay)
                   for ax, ay in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]
        pts = np.array([_to_px(kitchen, x, y) for x, y in corners], dtype=np.int32)
        cv2.fillPoly(img, [pts], (190, 190, 190))
        cv2.polylines(img, [pts], True, (120, 120, 120), 1)
    for f in kitchen.fixtures:
        if f.type == "drawer" and f.level != "top":
            continue
        run = kitchen.runs[f.run]
        centre = run.module_centres_m[f.module]
        depth = 0.25 if f.type == "object" else 0.08
        base = 0.30 if f.type == "object" else 0.0
        corners = [run.point_world(centre + a, base + b) for a, b in
                   ((-f.width_m / 2 + 0.05, -depth / 2), (f.width_m / 2 - 0.05, -depth / 2),
                    (f.width_m / 2 - 0.05, depth / 2), (-f.width_m / 2 + 0.05, depth / 2))]
        pts = np.array([_to_px(kitchen, x, y) for x, y in corners], dtype=np.int32)
        colour = _TYPE_BGR.get(f.type, (0, 0, 0))
        cv2.fillPoly(img, [pts], colour)
        if f.name == highlight:
            cv2.polylines(img, [pts], True, (0, 0, 0), 3)
        lx, ly = run.point_world(centre - f.width_m / 2 + 0.05, base - 0.18)
        label = f.name if f.type != "drawer" else f.name.replace("_top", "")
        cv2.putText(img, label, _to_px(kitchen, lx, ly), cv2.FONT_HERSHEY_SIMPLEX, 0.3, colour,
                    1, cv2.LINE_AA)
    for label, pose in (poses or {}).items():
        draw_pose(img, kitchen, pose, (0, 0, 220), label)
    return img


def occupancy_image(kitchen: Kitchen) -> np.ndarray:
    """The occupancy grid, occupied black, with world y up."""
    grid = kitchen.occupancy.grid
    return np.where(grid[::-1], 0, 255).astype(np.uint8)


def write_scene(task_name: str, layout_id: int, style_id: int, out_dir: str | Path,
                seed: int = 0) -> dict:
    """Write topdown.png, ego.png, occupancy.png and scene.json for one task instance."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(layout_id, style_id)
    try:
        env.reset()
        kitchen = env.kitchen
        task = get_task(task_name, kitchen)
        inst = task.sample(np.random.default_rng(seed))
        task.apply(env, inst)
        target = task.target_fixture(inst)
        oracle = task.oracle_pose(target, inst.target_role)
        env.set_base_pose(oracle)
        frame = env.render_ego()
        poses = {"oracle": oracle}
        poses["start view"] = task.start_view_pose(inst)
        cv2.imwrite(str(out / "topdown.png"), topdown_image(kitchen, poses, target.name))
        cv2.imwrite(str(out / "ego.png"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / "occupancy.png"), occupancy_image(kitchen))
        occ = kitchen.occupancy
        scene = {
            "task": task_name, "layout": layout_id, "style": style_id, "seed": seed,
            "instance": inst.to_dict(),
            "room_m": list(kitchen.room_m),
            "fixtures": [f.to_dict() for f in kitchen.fixtures],
            "oracle_poses": {f.name: task.oracle_pose(f).to_dict() for f in task.candidates()},
            "target_pixel_share_at_oracle": frame.pixel_share(target.name),
            "occupancy": {"resolution_m": occ.resolution_m, "origin_xy_m": list(occ.origin_xy_m),
                          "shape": list(occ.shape)},
            "robot_footprint_m": {"x_min": ROBOT_FOOTPRINT.x_min_m, "x_max": ROBOT_FOOTPRINT.x_max_m,
                                  "y_min": ROBOT_FOOTPRINT.y_min_m, "y_max": ROBOT_FOOTPRINT.y_max_m},
        }
        scene["view_pose"] = task.start_view_pose(inst).to_dict()
        (out / "scene.json").write_text(json.dumps(scene, indent=2))
        return scene
    finally:
        env.close()
