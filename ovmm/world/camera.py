"""The robot's ego RGB-D camera: frames with metric depth and fixture segmentation, back-projection.

Camera frames follow MuJoCo's (OpenGL) convention: x to the image right, y up, looking along -z.
``T_world_camera`` and ``T_base_camera`` are 4x4 transforms of that frame. The base frame is the
robot's :class:`~ovmm.world.geometry.BasePose` lifted to 3D (origin on the floor under the yaw
pivot, x forward, z up).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from ovmm.world.geometry import BasePose

EGO_CAMERA = "ego"
EGO_SIZE_PX = 224
EGO_FOVY_DEG = 80.0
#: A fixture counts as visible when it covers at least this share of the ego image.
MIN_VISIBLE_PIXEL_SHARE = 0.005


@dataclass(frozen=True)
class EgoFrame:
    """One ego observation.

    ``segmentation`` holds, per pixel, an index into ``fixture_names`` or -1 for anything that is
    not a fixture or counter object (walls, counters, floor, the robot).
    """

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32, distance along the optical axis; inf where nothing
    segmentation: np.ndarray  # (H, W) int16
    fixture_names: tuple[str, ...]
    K: np.ndarray  # 3x3 intrinsics in pixels (principal point at the image centre)
    T_world_camera: np.ndarray  # 4x4
    base_pose: BasePose

    @property
    def T_base_camera(self) -> np.ndarray:
        """Camera pose in the base frame at capture time."""
        return np.linalg.inv(base_transform(self.base_pose)) @ self.T_world_camera

    def pixel_share(self, fixture_name: str) -> float:
        """Share of image pixels showing ``fixture_name`` (0 if it is not in this kitchen)."""
        if fixture_name not in self.fixture_names:
            return 0.0
        idx = self.fixture_names.index(fixture_name)
        return float(np.count_nonzero(self.segmentation == idx)) / self.segmentation.size


def base_transform(pose: BasePose) -> np.ndarray:
    """4x4 ``T_world_base`` of a planar base pose."""
    c, s = math.cos(pose.heading_rad), math.sin(pose.heading_rad)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3] = pose.x_m, pose.y_m
    return T


def intrinsics(width_px: int, height_px: int, fovy_deg: float) -> np.ndarray:
    """Pinhole intrinsics of a MuJoCo camera (square pixels, centred principal point)."""
    f = (height_px / 2) / math.tan(math.radians(fovy_deg) / 2)
    return np.array([[f, 0.0, width_px / 2], [0.0, f, height_px / 2], [0.0, 0.0, 1.0]])


def is_visible(fixture_name: str, frame: EgoFrame,
               min_pixel_share: float = MIN_VISIBLE_PIXEL_SHARE) -> bool:
    """Whether the named fixture covers at least ``min_pixel_share`` of the ego image."""
    return frame.pixel_share(fixture_name) >= min_pixel_share


def backproject(frame: EgoFrame, max_depth_m: float = 6.0, stride: int = 1) -> np.ndarray:
    """Back-project an ego frame into an N x 6 point cloud (xyz in the base frame, rgb in [0, 1]).

    Pixels with no surface or beyond ``max_depth_m`` are dropped; ``stride`` subsamples pixels.
    """
    depth = frame.depth_m[::stride, ::stride]
    rgb = frame.rgb[::stride, ::stride]
    h, w = frame.depth_m.shape
    vs, us = np.mgrid[0:h:stride, 0:w:stride]
    fx, fy, cx, cy = frame.K[0, 0], frame.K[1, 1], frame.K[0, 2], frame.K[1, 2]
    valid = np.isfinite(depth) & (depth > 0) & (depth <= max_depth_m)
    z = depth[valid].astype(np.float64)
    x_cam = (us[valid] + 0.5 - cx) / fx * z
    y_cam = -(vs[valid] + 0.5 - cy) / fy * z
    pts_cam = np.stack([x_cam, y_cam, -z, np.ones_like(z)], axis=0)
    pts_base = (frame.T_base_camera @ pts_cam)[:3].T
    colours = rgb[valid].astype(np.float64) / 255.0
    return np.concatenate([pts_base, colours], axis=1).astype(np.float32)


#: Vertex count from which a mesh that passes the bounding-box test is also tested vertex by
#: vertex (:meth:`EgoRenderer._update_scene`).
BIG_MESH_VERTICES = 5000


#: Convex-hull vertices by mesh content: every kitchen has the same robot, so each of its meshes'
#: hull is computed once per process (about 40 ms each).
_HULLS: dict[bytes, np.ndarray] = {}


def _hull_vertices(verts: np.ndarray) -> np.ndarray:
    """The vertices of a point set's convex hull (all of them where the hull is degenerate)."""
    from scipy.spatial import ConvexHull, QhullError

    key = hashlib.blake2b(verts.tobytes(), digest_size=16).digest()
    if key not in _HULLS:
        try:
            _HULLS[key] = np.ascontiguousarray(verts[ConvexHull(verts).vertices])
        except (QhullError, ValueError):  # flat or too few points: test every vertex
            _HULLS[key] = verts
    return _HULLS[key]


def _offscreen_renderer(model: mujoco.MjModel, size_px: int, samples: int | None) -> mujoco.Renderer:
    """A ``mujoco.Renderer`` with a ``size_px`` square offscreen buffer of ``samples`` multisamples.

    ``samples=None`` keeps the model's. The GL context reads both from the model when it is made;
    the model is left as it was.
    """
    vis = model.vis
    saved = (vis.global_.offwidth, vis.global_.offheight, vis.quality.offsamples)
    try:
        vis.global_.offwidth = vis.global_.offheight = size_px
        if samples is not None:
            vis.quality.offsamples = samples
        return mujoco.Renderer(model, size_px, size_px)
    finally:
        vis.global_.offwidth, vis.global_.offheight, vis.quality.offsamples = saved


class EgoRenderer:
    """Renders the ego camera of one compiled model: RGB, metric depth and fixture segmentation.

    ``geom_fixture`` maps each geom id to a fixture index (or -1); only the visual geom group
    (robosuite's group 1) is drawn, so collision meshes never show.

    ``antialias`` keeps the model's multisampling (``vis.quality.offsamples``, 4 in these
    kitchens) for the colour pass; without it the software renderer draws about 1.7x faster and the
    RGB differs only along edges (depth and segmentation are the same bits either way: the id-colour
    pass is not resolved across samples). Episodes render antialiased; view-memory tours need not.
    The offscreen buffer is sized to the frame, not to the model's 640x480 default (the same bits,
    less to clear and resolve).
    """

    def __init__(self, model: mujoco.MjModel, geom_fixture: np.ndarray,
                 fixture_names: tuple[str, ...], camera: str = EGO_CAMERA,
                 size_px: int = EGO_SIZE_PX, antialias: bool = True):
        self.model = model
        self.camera_id = model.camera(camera).id
        self.size_px = size_px
        self.antialias = antialias
        self.renderer = _offscreen_renderer(model, size_px, None if antialias else 0)
        self.option = mujoco.MjvOption()
        self.option.geomgroup[:] = 0
        self.option.geomgroup[1] = 1
        self.option.sitegroup[:] = 0
        # geom id -> fixture index, with one extra slot for "no geom" (objid -1).
        self._lut = np.concatenate([np.asarray(geom_fixture, dtype=np.int16), [-1]])
        self.fixture_names = fixture_names
        self.K = intrinsics(size_px, size_px, float(model.cam_fovy[self.camera_id]))
        # Frustum culling is exact only where nothing outside the view can show in it: no
        # reflective material, no light casting shadows (checked on the compiled model).
        self.cull = bool(model.mat_reflectance.max(initial=0.0) == 0.0 and not model.light_castshadow.any())
        t = math.tan(math.radians(float(model.cam_fovy[self.camera_id])) / 2)
        # Outward normals of the frustum's four side planes through the camera (camera frame,
        # looking along -z), then of the plane behind it: (5, 3).
        self._planes = np.array([(1.0, 0.0, t), (-1.0, 0.0, t), (0.0, 1.0, t), (0.0, -1.0, t),
                                 (0.0, 0.0, 1.0)])
        # Meshes big enough that testing their vertices costs less than drawing them (the robot's
        # base and arm links): geom id -> (V, 3) vertices of the mesh's convex hull in the geom's
        # frame. A plane has all of a mesh on its far side exactly when it has all the hull's
        # vertices there, and the hulls keep about 6 % of the vertices.
        self._big_meshes = {}
        for g in range(model.ngeom):
            mesh = model.geom_dataid[g]
            if (model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and model.geom_group[g] == 1
                    and model.mesh_vertnum[mesh] >= BIG_MESH_VERTICES):
                start = model.mesh_vertadr[mesh]
                verts = model.mesh_vert[start:start + model.mesh_vertnum[mesh]].astype(np.float64)
                self._big_meshes[g] = _hull_vertices(verts)

    def _update_scene(self, data: mujoco.MjData) -> None:
        """The scene of the ego camera, with the geoms wholly outside its view left out.

        The software renderer's time goes to the scene's geometry, not its pixels, and most of it
        is the robot's own meshes (about 410 000 vertices; the arm is in view, the base mostly
        not). A geom is left out when its bounding box lies wholly outside one side plane of the
        view frustum or behind the camera; planes (no bounds) always stay. A big mesh whose box
        reaches into the view is left out when all its vertices lie outside one such plane (its
        convex hull does then too): the base's meshes under the camera, which the box test keeps
        in every view. Without reflections or shadows the image, depth and segmentation are
        bit-identical to the unculled render (tested on tour views in three layouts and styles).
        """
        r, m = self.renderer, self.model
        if not self.cull:
            r.update_scene(data, camera=self.camera_id, scene_option=self.option)
            return
        # Each geom's bounding box (MuJoCo's geom_aabb: centre and half sizes in the geom's frame)
        # against the four side planes of the frustum, in the camera frame (looking along -z).
        R_cam = data.cam_xmat[self.camera_id].reshape(3, 3)
        R_geom = data.geom_xmat.reshape(-1, 3, 3)
        centre_w = data.geom_xpos + np.einsum("gij,gj->gi", R_geom, m.geom_aabb[:, :3])
        centre = (centre_w - data.cam_xpos[self.camera_id]) @ R_cam
        axes = np.einsum("ji,gjk->gik", R_cam, R_geom)  # geom axes in the camera frame (columns)
        # Each box's reach along each plane's normal, (G, 5): all five planes in one product.
        reach = np.einsum("gpk,gk->gp", np.abs(np.einsum("pi,gik->gpk", self._planes, axes)),
                          m.geom_aabb[:, 3:])
        outside = (centre @ self._planes.T > reach).any(1)
        outside &= m.geom_rbound > 0  # planes have no bounds: always drawn
        for g, verts in self._big_meshes.items():
            if not outside[g]:  # its vertices in the camera frame, against every plane at once
                offset = centre[g] - axes[g] @ m.geom_aabb[g, :3]
                outside[g] = bool(((verts @ axes[g].T + offset) @ self._planes.T > 0).all(0).any())
        groups = m.geom_group.copy()
        try:
            m.geom_group[outside] = 5  # a group the ego option does not draw
            r.update_scene(data, camera=self.camera_id, scene_option=self.option)
        finally:
            m.geom_group[:] = groups

    def render(self, data: mujoco.MjData, base_pose: BasePose) -> EgoFrame:
        """Render one frame from the current state (kinematics must be up to date).

        Two GL passes: the shaded colour pass, then one flat id-colour pass read for both the
        segmentation and the depth buffer. MuJoCo's own depth rendering draws in that same
        id-colour mode, so the depth is bit-identical to a separate depth pass, for two thirds
        of the cost (the software renderer's time goes to the scene's geometry, not its pixels).
        """
        r = self.renderer
        self._update_scene(data)
        rgb = r.render().copy()
        seg_rgb, depth_buffer = self._id_colour_pass()
        segmentation = self._fixture_ids(seg_rgb)
        depth = self._metric_depth(depth_buffer)
        far = self.model.vis.map.zfar * self.model.stat.extent
        depth[depth >= far * 0.999] = np.inf
        T = np.eye(4)
        T[:3, :3] = data.cam_xmat[self.camera_id].reshape(3, 3)
        T[:3, 3] = data.cam_xpos[self.camera_id]
        return EgoFrame(rgb=rgb, depth_m=depth, segmentation=segmentation,
                        fixture_names=self.fixture_names, K=self.K, T_world_camera=T,
                        base_pose=base_pose)

    def render_segmentation(self, data: mujoco.MjData) -> np.ndarray:
        """(H, W) int16 fixture index per pixel (-1 none) of the current state, alone.

        One id-colour pass and no colour pass: the same bits as :meth:`render`'s segmentation, for
        what labels need (e.g. how much of a fixture the arm hides) at a fraction of the cost.
        """
        self._update_scene(data)
        seg_rgb, _ = self._id_colour_pass()
        return self._fixture_ids(seg_rgb)

    def _fixture_ids(self, seg_rgb: np.ndarray) -> np.ndarray:
        ids, types = self._segment_ids(seg_rgb)
        return self._lut[np.where(types == int(mujoco.mjtObj.mjOBJ_GEOM), ids, -1)]

    # MuJoCo's Renderer reads one buffer per draw; this reads two from one draw, with the Renderer's
    # own conversions (mujoco/rendering/classic/renderer.py, pinned mujoco 3.9.0).
    def _id_colour_pass(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.renderer
        scene = r._scene
        flags = scene.flags.copy()
        scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            r._gl_context.make_current()
            h, w = r.height, r.width
            seg, buf = np.empty((h, w, 3), np.uint8), np.empty((h, w), np.float32)
            mujoco.mjr_render(r._rect, scene, r._mjr_context)
            mujoco.mjr_readPixels(seg, buf, r._rect, r._mjr_context)
        finally:
            np.copyto(scene.flags, flags)
        return np.flipud(seg), np.flipud(buf)

    def _segment_ids(self, seg_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        scene = self.renderer._scene
        image = seg_rgb.astype(np.uint32)
        segid = image[..., 0] + image[..., 1] * (2 ** 8) + image[..., 2] * (2 ** 16)
        lut = np.full((scene.ngeom + 1, 2), -1, dtype=np.int32)  # segid 0 is the background
        geoms = [g for g in scene.geoms[:scene.ngeom] if g.segid != -1]
        rows = np.array([g.segid + 1 for g in geoms], np.int32)
        lut[rows, 0] = [g.objid for g in geoms]
        lut[rows, 1] = [g.objtype for g in geoms]
        out = lut[segid]
        return out[..., 0], out[..., 1]

    def _metric_depth(self, buf: np.ndarray) -> np.ndarray:
        extent = self.model.stat.extent
        zfar = np.float32(self.model.vis.map.zfar * extent)
        znear = np.float32(self.model.vis.map.znear * extent)
        c = -(zfar + znear) / (zfar - znear)
        d = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c, d = np.float32(-0.5) * c - np.float32(0.5), np.float32(-0.5) * d  # reversed z
        return (d / (buf.astype(np.float64) + c)).astype(np.float32)

    def close(self) -> None:
        """Release the GL context."""
        self.renderer.close()
