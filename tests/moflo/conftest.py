"""Shared fixtures of the MoFlo tests: tiny configs, a synthetic ego frame, the MiniLM encoder."""

import math

import numpy as np
import pytest
import torch

from moflo.config import HeadConfig, MoFloConfig, PointBertConfig, TextConfig
from ovmm.world.camera import EgoFrame, base_transform, intrinsics
from ovmm.world.geometry import BasePose

TINY = MoFloConfig(
    name="tiny",
    visual=PointBertConfig(num_points=256, num_groups=8, group_size=8, encoder_dim=32, trans_dim=32,
                           depth=1, num_heads=2),
    text=TextConfig(encoder="minilm", dim=384, max_tokens=12),
    head=HeadConfig(d_model=32, depth=2, num_heads=2, dropout=0.0, gmm_components=3),
)


@pytest.fixture(autouse=True)
def one_thread():
    """Run each test on one intra-op thread, restoring the setting after.

    Tiny models gain nothing from threads, and on a busy 2-core machine the thread hand-offs
    (LayerNorm backward above all) cost tens of milliseconds per call.
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_config() -> MoFloConfig:
    """A config small enough to train in a second on one core."""
    return TINY


@pytest.fixture(scope="session")
def minilm():
    """The shipped MiniLM token encoder (loaded once: it takes seconds)."""
    from moflo.text import MiniLMTokenEncoder

    return MiniLMTokenEncoder(max_tokens=TINY.text.max_tokens)


def synthetic_frame(pose: BasePose, size_px: int = 24, seed: int = 0) -> EgoFrame:
    """An ego frame of a noisy wall 2 m ahead, seen by a camera 1.9 m up pitched 45 deg down."""
    rng = np.random.default_rng(seed)
    pitch = math.radians(45.0)
    forward = np.array([math.cos(pitch), 0.0, -math.sin(pitch)])
    z_cam = -forward
    y_cam = np.array([math.sin(pitch), 0.0, math.cos(pitch)])
    x_cam = np.cross(y_cam, z_cam)
    T_base_camera = np.eye(4)
    T_base_camera[:3, :3] = np.column_stack([x_cam, y_cam, z_cam])
    T_base_camera[:3, 3] = [0.05, 0.0, 1.9]
    depth = (2.0 + 0.2 * rng.random((size_px, size_px))).astype(np.float32)
    depth[0, 0] = np.inf
    return EgoFrame(rgb=rng.integers(0, 255, (size_px, size_px, 3), dtype=np.uint8), depth_m=depth,
                    segmentation=np.full((size_px, size_px), -1, dtype=np.int16), fixture_names=(),
                    K=intrinsics(size_px, size_px, 80.0), T_world_camera=base_transform(pose) @ T_base_camera,
                    base_pose=pose)


@pytest.fixture(scope="session")
def make_frame():
    """:func:`synthetic_frame` as a fixture (test modules cannot import conftest)."""
    return synthetic_frame
