"""View memory tests: tour poses re-checked on the occupancy map, exact save/load, versioned format."""

import json
import math

import numpy as np
import pytest

from nav.memory import FORMAT_VERSION, META_FILE, ViewMemory, build_memory, tour_headings, tour_poses
from ovmm.world.env import ROBOT_FOOTPRINT
from ovmm.world.kitchen import build_kitchen

SPACING_M = 1.0
N_HEADINGS = 4
CLEARANCE_M = 0.05


@pytest.fixture(scope="module")
def memory(env_cache):
    env = env_cache(0)
    return build_memory(0, 0, task="close_drawer", seed=3, spacing_m=1.5, n_headings=2,
                        clearance_m=CLEARANCE_M, progress=False, env=env)


@pytest.mark.parametrize("layout", [0, 3, 7])
def test_tour_poses_are_collision_free_and_cover_the_floor(layout):
    kitchen = build_kitchen(layout, 0)
    occ = kitchen.occupancy
    poses = tour_poses(kitchen, ROBOT_FOOTPRINT, SPACING_M, N_HEADINGS, CLEARANCE_M)
    assert poses
    headings = tour_headings(N_HEADINGS)
    for p in poses:
        assert not occ.footprint_collides(p, ROBOT_FOOTPRINT, CLEARANCE_M), p
        assert any(math.isclose(p.heading_rad, h) for h in headings)
    xy = np.array([[p.x_m, p.y_m] for p in poses])
    # Every cell where the robot fits at any heading is within a grid square's diagonal of a pose.
    rows, cols = np.nonzero(occ.free_mask_for(ROBOT_FOOTPRINT, CLEARANCE_M))
    free_xy = np.array([occ.cell_centre_world(r, c) for r, c in zip(rows[::7], cols[::7], strict=True)])
    nearest_m = np.min(np.linalg.norm(free_xy[:, None, :] - xy[None, :, :], axis=2), axis=1)
    assert nearest_m.max() <= SPACING_M * math.sqrt(2) + 1e-9
    # Open floor far from the counters gets every heading.
    assert any(sum(1 for q in poses if (q.x_m, q.y_m) == (p.x_m, p.y_m)) == N_HEADINGS for p in poses)


def test_memory_views_match_their_poses_and_task_state(memory, env_cache):
    assert len(memory) > 0
    assert memory.rgb.shape[1:] == (224, 224, 3) and memory.rgb.dtype == np.uint8
    assert memory.task_instance["task"] == "close_drawer"
    env = env_cache(0)
    frame = memory.frame(len(memory) // 2)
    env.set_base_pose(frame.base_pose)
    assert np.allclose(env.render_ego().T_world_camera, frame.T_world_camera)


def test_save_load_round_trip_is_identical(memory, tmp_path):
    memory.save(tmp_path / "mem")
    loaded = ViewMemory.load(tmp_path / "mem")
    for name in ("poses", "K", "T_world_camera", "rgb", "depth_m", "segmentation"):
        a, b = getattr(memory, name), getattr(loaded, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert [memory.pose(i) for i in range(len(memory))] == [loaded.pose(i) for i in range(len(loaded))]
    for name in ("layout_id", "style_id", "task", "seed", "spacing_m", "n_headings", "clearance_m",
                 "fixture_names", "task_instance", "arm"):
        assert getattr(memory, name) == getattr(loaded, name), name
    meta = json.loads((tmp_path / "mem" / META_FILE).read_text())
    assert meta["format_version"] == FORMAT_VERSION and meta["headings"] == 2 and meta["arm"] == "stowed"
    assert meta["antialias"] is False and loaded.antialias is False
    del meta["arm"], meta["antialias"]  # saved before these were recorded: toured at home, multisampled
    (tmp_path / "mem" / META_FILE).write_text(json.dumps(meta))
    old = ViewMemory.load(tmp_path / "mem")
    assert old.arm == "home" and old.antialias is True


def test_a_multisampled_tour_keeps_the_episode_renderers_frames(memory, env_cache):
    env = env_cache(0)
    smooth = build_memory(0, 0, task="close_drawer", seed=3, spacing_m=1.5, n_headings=2,
                          clearance_m=CLEARANCE_M, progress=False, env=env, antialias=True)
    assert smooth.antialias and np.array_equal(smooth.poses, memory.poses)
    assert np.array_equal(smooth.depth_m, memory.depth_m)
    assert np.array_equal(smooth.segmentation, memory.segmentation)
    assert not np.array_equal(smooth.rgb, memory.rgb)
    picks = [0, len(smooth) - 1]
    frames = env.render_ego_at([smooth.pose(i) for i in picks], arm="stowed")
    assert all(np.array_equal(f.rgb, smooth.rgb[i]) for f, i in zip(frames, picks, strict=True))


def test_the_tour_stows_the_arm_out_of_every_view(memory, env_cache):
    env = env_cache(0)
    assert memory.arm == "stowed"
    home = build_memory(0, 0, task="close_drawer", seed=3, spacing_m=1.5, n_headings=2,
                        clearance_m=CLEARANCE_M, progress=False, env=env, arm="home")
    assert home.arm == "home" and np.array_equal(home.poses, memory.poses)
    # The home posture puts the gripper in the lower middle of every view; stowed, nothing is
    # nearer there than what lies behind it.
    patch = (slice(None), slice(160, None), slice(80, 144))
    assert (home.depth_m[patch] < memory.depth_m[patch]).any(axis=(1, 2)).all()
    assert (memory.depth_m[patch] >= home.depth_m[patch]).all()
    with pytest.raises(ValueError, match=r"allowed: \['home', 'stowed'\]"):
        build_memory(0, 0, spacing_m=1.5, n_headings=2, progress=False, env=env, arm="up")


def test_unknown_format_version_is_a_clear_error(memory, tmp_path):
    memory.save(tmp_path / "mem")
    meta_path = tmp_path / "mem" / META_FILE
    meta = json.loads(meta_path.read_text())
    meta["format_version"] = 99
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"meta\.json.*format_version 99") as err:
        ViewMemory.load(tmp_path / "mem")
    assert str(meta_path) in str(err.value)


def test_missing_memory_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="meta.json"):
        ViewMemory.load(tmp_path / "nothing")
