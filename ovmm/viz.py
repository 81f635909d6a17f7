"""rerun recordings of episodes: the one module that talks to rerun.

Each episode's ``episode.rrd`` holds, on the ``step`` time line: the ego RGB and depth at the
query pose and at the reached pose, the back-projected point cloud (world frame), the retrieved
memory view, the start, query and predicted poses, the planned paths, the robot's trajectory and
the outcome. Open one with ``rerun episode.rrd``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import rerun as rr

from ovmm.world.camera import EgoFrame, backproject, base_transform
from ovmm.world.geometry import BasePose

_POSE_COLOURS = {"start": (120, 120, 120), "query": (40, 120, 230), "predicted": (230, 60, 40),
                 "oracle": (40, 180, 60), "reached": (200, 160, 0)}


class EpisodeRecording:
    """Writes one episode's rerun recording to ``path``."""

    def __init__(self, path: str | Path, episode_name: str):
        self.file = Path(path)
        self.rec = rr.RecordingStream("ovmm", recording_id=episode_name)
        self.rec.save(str(self.file))
        self._step = 0

    def at(self, step: int) -> None:
        """Move the time cursor to a control step."""
        self._step = int(step)
        self.rec.set_time("step", sequence=self._step)

    def ego(self, name: str, frame: EgoFrame) -> None:
        """Ego RGB, depth and the point cloud in the world frame."""
        self.rec.log(f"ego/{name}/rgb", rr.Image(frame.rgb))
        depth = np.where(np.isfinite(frame.depth_m), frame.depth_m, 0.0).astype(np.float32)
        self.rec.log(f"ego/{name}/depth", rr.DepthImage(depth, meter=1.0))
        cloud = backproject(frame, stride=2)
        T = base_transform(frame.base_pose)
        xyz = cloud[:, :3] @ T[:3, :3].T + T[:3, 3]
        self.rec.log(f"world/cloud/{name}", rr.Points3D(xyz, colors=(cloud[:, 3:] * 255).astype(np.uint8),
                                                       radii=0.004))

    def memory_view(self, rgb: np.ndarray, pose: BasePose, score: float) -> None:
        """The memory view the navigator retrieved."""
        self.rec.log("nav/retrieved_view", rr.Image(rgb))
        self.rec.log("nav/retrieved_score", rr.TextLog(f"score {score:.3f} at {pose}"))

    def pose(self, name: str, pose: BasePose) -> None:
        """A base pose as an arrow on the floor."""
        c, s = math.cos(pose.heading_rad), math.sin(pose.heading_rad)
        self.rec.log(f"world/poses/{name}", rr.Arrows3D(origins=[[pose.x_m, pose.y_m, 0.02]],
                                                        vectors=[[0.4 * c, 0.4 * s, 0.0]],
                                                        colors=[_POSE_COLOURS.get(name, (0, 0, 0))]))

    def base_path(self, name: str, poses: list[BasePose] | tuple[BasePose, ...]) -> None:
        """A planned base path."""
        if len(poses) < 2:
            return
        pts = [[p.x_m, p.y_m, 0.01] for p in poses]
        self.rec.log(f"world/paths/{name}", rr.LineStrips3D([pts]))

    def trajectory(self, poses: list[BasePose]) -> None:
        """The base trajectory actually driven."""
        if len(poses) >= 2:
            self.rec.log("world/trajectory", rr.LineStrips3D([[[p.x_m, p.y_m, 0.005] for p in poses]],
                                                             colors=[(200, 160, 0)]))

    def outcome(self, text: str) -> None:
        """The episode's outcome line."""
        self.rec.log("outcome", rr.TextLog(text))

    def close(self) -> None:
        """Flush the file."""
        self.rec.flush(blocking=True)


def recorded_entities(path: str | Path) -> set[str]:
    """Entity paths present in a recording (tests and ``ovmm replay`` use this to check one)."""
    import rerun.dataframe as rd

    recording = rd.load_recording(str(path))
    return {str(c.entity_path) for c in recording.schema().component_columns()}
