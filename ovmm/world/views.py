"""Views of the scene as captured from other base poses: what a placer may render without moving.

A :class:`SceneViews` wraps the episode's simulator; :meth:`SceneViews.render` renders the ego
frame from each asked pose and restores the full state after every call
(:meth:`ovmm.world.env.OvmmKitchen.render_ego_at`), so nothing the episode records or replays
changes. It stands in for a reconstruction of the scene (Mobi-π's Gaussian splatting field), an
ideal one: the fixtures as they stand, the robot's arm as it is.
"""

from __future__ import annotations

from ovmm.world.camera import EgoFrame
from ovmm.world.geometry import BasePose


class SceneViews:
    """Ego frames from other base poses of one simulator's current scene.

    Args:
        env: The :class:`~ovmm.world.env.OvmmKitchen` (not a recording wrapper: renders are no
            events of the episode).

    Attributes:
        renders: Frames rendered so far.
    """

    def __init__(self, env):
        self.env = getattr(env, "_env", env)  # a RecordingEnv's wrapped simulator
        self.renders = 0

    def render(self, poses: list[BasePose]) -> list[EgoFrame]:
        """One ego frame per pose; the simulator's state is the same before and after."""
        frames = self.env.render_ego_at(list(poses))
        self.renders += len(frames)
        return frames
