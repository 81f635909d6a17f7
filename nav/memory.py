"""View memory of one kitchen: egocentric RGB-D-segmentation frames gathered by a tour of the floor.

The tour visits a grid of base positions over the room (``spacing_m`` apart) and, at each, a set of
evenly spaced headings; every pose is collision-free (the robot footprint, grown by a clearance, is
checked against the kitchen's occupancy map). A grid square whose centre is blocked is visited at
its most open cell instead, so every square with free floor has a tour position. Each view keeps
the ego frame exactly as :meth:`~ovmm.world.env.OvmmKitchen.render_ego` returned it.

On disk a memory is a directory holding ``meta.json`` (format version, kitchen, task, tour
settings, fixture names) and ``views.npz`` (poses, camera poses and intrinsics, depth,
segmentation, and the RGB frames as lossless PNGs), so a reload is bit-identical.
"""

from __future__ import annotations

import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ovmm.world.camera import EgoFrame
from ovmm.world.geometry import BasePose, wrap_angle
from ovmm.world.kitchen import Kitchen
from ovmm.world.occupancy import Footprint, OccupancyMap

#: Version of the on-disk layout written by :meth:`ViewMemory.save`.
FORMAT_VERSION = 1
#: The arm's posture on a tour unless told otherwise (see :func:`build_memory`).
DEFAULT_ARM = "stowed"
#: Whether a tour's colour frames are multisampled unless told otherwise (see :func:`build_memory`).
DEFAULT_ANTIALIAS = False
META_FILE = "meta.json"
ARRAYS_FILE = "views.npz"
#: Image embeddings of the views, one array per retrieval model (added after the tour).
EMBEDDINGS_FILE = "embeddings.npz"
DEFAULT_SPACING_M = 0.5
DEFAULT_N_HEADINGS = 8
DEFAULT_CLEARANCE_M = 0.05


@dataclass(eq=False)
class ViewMemory:
    """Ego views of one kitchen, with the poses they were taken from.

    Compared by identity (the retrievers cache per-memory indexes keyed on the object).

    Attributes:
        layout_id: Kitchen layout.
        style_id: Kitchen style.
        task: Task whose fixture states were applied before the tour, or None.
        seed: Seed of the task sample that set those states.
        spacing_m: Tour grid spacing.
        n_headings: Headings tried at each tour position.
        clearance_m: Margin around the footprint in the tour's collision check.
        fixture_names: Segmentation index -> fixture name.
        K: 3x3 camera intrinsics in pixels (the same for every view).
        poses: (N, 3) base poses ``[x_m, y_m, heading_rad]``.
        T_world_camera: (N, 4, 4) camera poses.
        rgb: (N, H, W, 3) uint8 frames.
        depth_m: (N, H, W) float32 depth along the optical axis (inf where nothing).
        segmentation: (N, H, W) int16 fixture index per pixel (-1 none).
        task_instance: The applied task instance (:meth:`TaskInstance.to_dict`), or None.
        arm: The arm's posture on the tour (:data:`ovmm.world.env.ARM_POSTURES`); memories saved
            before it was recorded were toured with the arm at ``home``.
        antialias: Whether the colour frames were multisampled (memories saved before it was
            recorded were).
        embeddings: Retrieval model key -> (N, D) float32 view embeddings (see
            :meth:`save_embeddings`); empty until a learned retriever indexes the memory.
    """

    layout_id: int
    style_id: int
    task: str | None
    seed: int
    spacing_m: float
    n_headings: int
    clearance_m: float
    fixture_names: tuple[str, ...]
    K: np.ndarray
    poses: np.ndarray
    T_world_camera: np.ndarray
    rgb: np.ndarray
    depth_m: np.ndarray
    segmentation: np.ndarray
    task_instance: dict | None = None
    arm: str = "home"
    antialias: bool = True
    embeddings: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        n = len(self.poses)
        shapes = {"poses": (self.poses.shape, (n, 3)), "T_world_camera": (self.T_world_camera.shape,
                                                                          (n, 4, 4)),
                  "rgb": (self.rgb.shape[:1] + self.rgb.shape[3:], (n, 3)),
                  "depth_m": (self.depth_m.shape, self.rgb.shape[:3]),
                  "segmentation": (self.segmentation.shape, self.rgb.shape[:3])}
        for name, (got, want) in shapes.items():
            if tuple(got) != tuple(want):
                raise ValueError(f"view memory {name} has shape {tuple(got)}, expected {tuple(want)}")

    def __len__(self) -> int:
        return len(self.poses)

    def pose(self, index: int) -> BasePose:
        """Base pose of view ``index``."""
        x, y, h = self.poses[index]
        return BasePose(float(x), float(y), float(h))

    def frame(self, index: int) -> EgoFrame:
        """View ``index`` as the ego frame it was rendered as."""
        return EgoFrame(rgb=self.rgb[index], depth_m=self.depth_m[index],
                        segmentation=self.segmentation[index], fixture_names=self.fixture_names,
                        K=self.K, T_world_camera=self.T_world_camera[index],
                        base_pose=self.pose(index))

    # -- disk ---------------------------------------------------------------------------------
    def save(self, directory: str | Path) -> Path:
        """Write ``meta.json`` and ``views.npz`` into ``directory`` (created); returns it."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        pngs = [_encode_png(im) for im in self.rgb]
        offsets = np.cumsum([0] + [len(p) for p in pngs]).astype(np.int64)
        blob = np.concatenate(pngs) if pngs else np.zeros(0, dtype=np.uint8)
        _savez_fast(out / ARRAYS_FILE, poses=self.poses, K=self.K, T_world_camera=self.T_world_camera,
                    depth_m=self.depth_m, segmentation=self.segmentation, rgb_png=blob,
                    rgb_png_offsets=offsets)
        meta = {
            "format_version": FORMAT_VERSION, "layout": self.layout_id, "style": self.style_id,
            "task": self.task, "seed": self.seed, "spacing_m": self.spacing_m,
            "headings": self.n_headings, "clearance_m": self.clearance_m,
            "fixture_names": list(self.fixture_names), "n_views": len(self),
            "image_hw_px": list(self.rgb.shape[1:3]), "task_instance": self.task_instance,
            "arm": self.arm, "antialias": self.antialias, "arrays": ARRAYS_FILE,
        }
        (out / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
        if self.embeddings:
            self.save_embeddings(out)
        return out

    def save_embeddings(self, directory: str | Path) -> Path:
        """Write ``embeddings`` to ``directory/embeddings.npz`` (beside a saved memory), atomically."""
        path = Path(directory) / EMBEDDINGS_FILE
        tmp = path.with_name(f".{path.stem}.tmp.npz")
        np.savez(tmp, **{k: np.asarray(v, dtype=np.float32) for k, v in self.embeddings.items()})
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, directory: str | Path) -> ViewMemory:
        """Read a memory written by :meth:`save`; a missing file or unknown version is an error."""
        meta_path = Path(directory) / META_FILE
        if not meta_path.is_file():
            raise FileNotFoundError(f"{meta_path}: not found; {directory} holds no view memory")
        meta = json.loads(meta_path.read_text())
        version = meta.get("format_version")
        if version != FORMAT_VERSION:
            raise ValueError(f"{meta_path}: view memory format_version {version!r} is not supported "
                             f"(this code reads format_version {FORMAT_VERSION}); rebuild the memory")
        arrays_path = Path(directory) / meta["arrays"]
        with np.load(arrays_path) as z:
            arrays = {k: z[k] for k in z.files}
        offsets, blob = arrays.pop("rgb_png_offsets"), arrays.pop("rgb_png")
        h, w = meta["image_hw_px"]
        rgb = np.stack([_decode_png(blob[a:b]) for a, b in zip(offsets[:-1], offsets[1:], strict=True)]) \
            if meta["n_views"] else np.zeros((0, h, w, 3), dtype=np.uint8)
        if len(rgb) != meta["n_views"]:
            raise ValueError(f"{arrays_path}: holds {len(rgb)} views, {meta_path} says {meta['n_views']}")
        embeddings = {}
        emb_path = Path(directory) / EMBEDDINGS_FILE
        if emb_path.is_file():
            with np.load(emb_path) as z:
                # Arrays of another length belong to another tour; the retriever recomputes them.
                embeddings = {k: z[k] for k in z.files if len(z[k]) == meta["n_views"]}
        return cls(embeddings=embeddings,
                   layout_id=int(meta["layout"]), style_id=int(meta["style"]), task=meta["task"],
                   seed=int(meta["seed"]), spacing_m=float(meta["spacing_m"]),
                   n_headings=int(meta["headings"]), clearance_m=float(meta["clearance_m"]),
                   fixture_names=tuple(meta["fixture_names"]), rgb=rgb,
                   task_instance=meta["task_instance"], arm=meta.get("arm", "home"),
                   antialias=bool(meta.get("antialias", True)), **arrays)


def _savez_fast(path: Path, **arrays: np.ndarray) -> None:
    """``np.savez_compressed`` at deflate level 1.

    The same file format (``np.load`` reads it), about 8 % larger, written in half the time (the
    depth maps are most of it).
    """
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for name, array in arrays.items():
            with z.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(array), allow_pickle=False)


def _encode_png(rgb: np.ndarray) -> np.ndarray:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding of a view failed")
    return buf.ravel()


def _decode_png(buf: np.ndarray) -> np.ndarray:
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("a view's PNG data is corrupt")
    return np.ascontiguousarray(bgr[..., ::-1])


def tour_tag(arm: str, antialias: bool) -> str:
    """How a tour was rendered, for cache folder names: ``arm-stowed`` or ``arm-stowed_aliased``."""
    return f"arm-{arm}{'' if antialias else '_aliased'}"


def tour_headings(n_headings: int) -> list[float]:
    """``n_headings`` evenly spaced headings starting at 0 rad, wrapped to [-pi, pi)."""
    if n_headings < 1:
        raise ValueError(f"n_headings must be at least 1, got {n_headings}")
    return [wrap_angle(2 * math.pi * k / n_headings) for k in range(n_headings)]


def tour_poses(kitchen: Kitchen, footprint: Footprint, spacing_m: float = DEFAULT_SPACING_M,
               n_headings: int = DEFAULT_N_HEADINGS, clearance_m: float = DEFAULT_CLEARANCE_M,
               occupancy: OccupancyMap | None = None) -> list[BasePose]:
    """Collision-free tour poses over the kitchen floor.

    The room is cut into ``spacing_m`` squares. Each square's position is its centre, or, where
    no heading is free there, its cell farthest from any obstacle; at that position every heading
    whose grown footprint is free on the occupancy map (``occupancy``, default the static
    kitchen's; pass one with the scene's open drawers and doors) is kept.
    """
    if spacing_m <= 0:
        raise ValueError(f"spacing_m must be positive, got {spacing_m}")
    occ = occupancy if occupancy is not None else kitchen.occupancy
    dist = occ.distance_field_m
    headings = tour_headings(n_headings)
    x_min, x_max, y_min, y_max = kitchen.bounds_m
    nx, ny = math.ceil((x_max - x_min) / spacing_m), math.ceil((y_max - y_min) / spacing_m)
    poses = []
    for iy in range(ny):
        for ix in range(nx):
            sq = (x_min + ix * spacing_m, min(x_min + (ix + 1) * spacing_m, x_max),
                  y_min + iy * spacing_m, min(y_min + (iy + 1) * spacing_m, y_max))
            centre = ((sq[0] + sq[1]) / 2, (sq[2] + sq[3]) / 2)
            free = _free_poses(occ, footprint, clearance_m, centre, headings)
            if not free:
                free = _free_poses(occ, footprint, clearance_m, _most_open_point(occ, dist, sq),
                                   headings)
            poses.extend(free)
    return poses


def _free_poses(occ, footprint, clearance_m, xy, headings) -> list[BasePose]:
    poses = [BasePose(float(xy[0]), float(xy[1]), h) for h in headings]
    collides = occ.footprints_collide(poses, footprint, clearance_m)
    return [p for p, hit in zip(poses, collides, strict=True) if not hit]


def _most_open_point(occ, dist: np.ndarray, square) -> tuple[float, float]:
    x0, x1, y0, y1 = square
    (r0, c0), (r1, c1) = occ.world_to_cell(np.array([[x0, y0], [x1, y1]]))
    r0, c0 = max(r0, 0), max(c0, 0)
    r1, c1 = min(r1, dist.shape[0]), min(c1, dist.shape[1])
    block = dist[r0:r1, c0:c1]
    r, c = np.unravel_index(int(np.argmax(block)), block.shape)
    return occ.cell_centre_world(int(r0 + r), int(c0 + c))


def reset_to_task(env, task: str | None, seed: int = 0):
    """Reset ``env`` and apply ``task``'s fixture start states drawn with ``seed``, as a tour does.

    Returns the task instance (None, and the kitchen as reset, when ``task`` is None).
    """
    from ovmm.world.tasks import get_task

    env.reset()
    if task is None:
        return None
    t = get_task(task, env.kitchen)
    instance = t.sample(np.random.default_rng(seed))
    t.apply(env, instance)
    return instance


def build_memory(layout_id: int, style_id: int = 0, task: str | None = None, seed: int = 0,
                 spacing_m: float = DEFAULT_SPACING_M, n_headings: int = DEFAULT_N_HEADINGS,
                 clearance_m: float = DEFAULT_CLEARANCE_M, progress: bool = True,
                 env=None, arm: str = DEFAULT_ARM, antialias: bool = DEFAULT_ANTIALIAS) -> ViewMemory:
    """Tour a kitchen and render a view at every tour pose.

    Args:
        layout_id: Kitchen layout.
        style_id: Kitchen style.
        task: Task name; when given, its instance drawn from ``default_rng(seed)`` sets the
            fixtures' start states (e.g. the open drawer) before the tour.
        seed: Seed of that task sample.
        spacing_m: Tour grid spacing.
        n_headings: Evenly spaced headings per tour position.
        clearance_m: Margin the robot footprint is grown by in the collision check.
        progress: Show a tqdm progress bar over the views.
        env: An environment of this kitchen to reuse (it is reset); a new one is built and closed
            otherwise.
        arm: The arm's posture on the tour, one of :data:`ovmm.world.env.ARM_POSTURES`:
            ``stowed`` (the default) keeps the gripper out of every view, so no view hides a
            fixture behind it, and a tour renders about 2x faster because the arm's meshes leave the
            camera's frustum; ``home`` tours with the arm as the policy starts.
        antialias: Multisample the colour frames as an episode's are. Off (the default) the tour
            renders about 1.7x faster; depth and segmentation are the same bits either way, the RGB
            differs only along edges.

    Returns:
        The memory.
    """
    from ovmm.world.env import ARM_POSTURES, ROBOT_FOOTPRINT, make_env

    if arm not in ARM_POSTURES:
        raise ValueError(f"unknown arm posture {arm!r} for the tour; allowed: {list(ARM_POSTURES)}")
    own_env = env is None
    if own_env:
        env = make_env(layout_id, style_id)
    elif (env.kitchen.layout_id, env.kitchen.style_id) != (layout_id, style_id):
        raise ValueError(f"env is kitchen (layout {env.kitchen.layout_id}, style "
                         f"{env.kitchen.style_id}), asked for (layout {layout_id}, style {style_id})")
    try:
        instance = reset_to_task(env, task, seed)
        occupancy = (env.kitchen.occupancy_with_open(dict(instance.initial_joints)) if instance is not None
                     else env.kitchen.occupancy)
        poses = tour_poses(env.kitchen, ROBOT_FOOTPRINT, spacing_m, n_headings, clearance_m, occupancy)
        if not poses:
            raise ValueError(f"layout {layout_id}: no collision-free tour pose at spacing {spacing_m} m")
        frames = []
        with tqdm(total=len(poses), desc=f"view memory layout {layout_id}", unit="view",
                  disable=not progress) as bar:
            for start in range(0, len(poses), 32):  # chunks: the bar moves, the state restores once each
                chunk = poses[start:start + 32]
                frames.extend(env.render_ego_at(chunk, arm="stowed" if arm == "stowed" else "current",
                                                antialias=antialias))
                bar.update(len(chunk))
        fixture_names = tuple(env.fixture_names)
    finally:
        if own_env:
            env.close()
    return ViewMemory(
        layout_id=layout_id, style_id=style_id, task=task, seed=seed, spacing_m=float(spacing_m),
        n_headings=int(n_headings), clearance_m=float(clearance_m), fixture_names=fixture_names,
        K=frames[0].K.copy(), poses=np.array([p.as_array() for p in poses], dtype=np.float64),
        T_world_camera=np.array([f.T_world_camera for f in frames]),
        rgb=np.array([f.rgb for f in frames], dtype=np.uint8),
        depth_m=np.array([f.depth_m for f in frames], dtype=np.float32),
        segmentation=np.array([f.segmentation for f in frames], dtype=np.int16),
        task_instance=instance.to_dict() if instance is not None else None, arm=arm,
        antialias=bool(antialias))
