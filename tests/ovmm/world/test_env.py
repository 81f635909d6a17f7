import math

import mujoco
import numpy as np
import pytest
import robosuite

from ovmm.world.camera import EgoRenderer, backproject, intrinsics
from ovmm.world.env import ACTION_DIM, OvmmKitchen
from ovmm.world.geometry import BasePose
from ovmm.world.tasks import get_task


def test_registered_with_robosuite():
    from robosuite.environments.base import REGISTERED_ENVS

    assert REGISTERED_ENVS["OvmmKitchen"] is OvmmKitchen
    assert "OvmmKitchen" in robosuite.ALL_ENVIRONMENTS  # what robosuite.make lists and accepts


def test_teleport_is_exact(env_cache):
    env = env_cache(0)
    pose = BasePose(2.1, 2.3, -2.5)
    env.set_base_pose(pose)
    got = env.base_pose()
    assert got.distance_to(pose)[0] < 1e-9 and got.distance_to(pose)[1] < 1e-9


def test_base_velocity_commands_move_in_the_base_frame(env_cache):
    env = env_cache(0)
    env.set_base_pose(BasePose(2.5, 2.2, math.pi / 2))
    action = np.zeros(ACTION_DIM)
    action[7] = 0.3  # forward, m/s
    for _ in range(20):
        env.step(action)
    p = env.base_pose()
    assert abs(p.x_m - 2.5) < 0.02
    assert 0.2 < p.y_m - 2.2 < 0.35
    action[:] = 0
    action[9] = 0.5  # yaw, rad/s
    for _ in range(20):
        env.step(action)
    assert 0.3 < env.base_pose().heading_rad - math.pi / 2 < 0.55


def test_bad_action_shape_is_refused(env_cache):
    with pytest.raises(ValueError, match="shape"):
        env_cache(0).step(np.zeros(3))


def _rollout(env, seed):
    task = get_task("close_drawer", env.kitchen)
    inst = task.sample(np.random.default_rng(seed))
    task.apply(env, inst)
    env.set_base_pose(task.oracle_pose(task.target_fixture(inst)))
    rng = np.random.default_rng(seed)
    for _ in range(15):
        env.step(np.concatenate([rng.uniform(-1, 1, 7), rng.uniform(-0.2, 0.2, 3)]))
    return env.get_state()


def test_same_seed_same_state_and_state_round_trip(env_cache):
    env = env_cache(2)
    a = _rollout(env, 5)
    env.reset()
    b = _rollout(env, 5)
    np.testing.assert_array_equal(a, b)
    env.reset()
    env.set_state(a)
    np.testing.assert_array_equal(env.get_state(), a)
    with pytest.raises(ValueError, match="values for this kitchen"):
        env.set_state(a[:-3])


def test_ego_frame_contents(env_cache):
    env = env_cache(0)
    task = get_task("close_drawer", env.kitchen)
    inst = task.sample(np.random.default_rng(0))
    task.apply(env, inst)
    env.set_base_pose(task.oracle_pose(task.target_fixture(inst)))
    frame = env.render_ego()
    assert frame.rgb.shape == (224, 224, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth_m.shape == (224, 224)
    finite = np.isfinite(frame.depth_m)
    assert finite.mean() > 0.99 and 0.1 < frame.depth_m[finite].min() < frame.depth_m[finite].max() < 8
    assert frame.segmentation.max() < len(frame.fixture_names)
    cloud = backproject(frame)
    assert cloud.shape[1] == 6 and len(cloud) > 40000
    # nothing is below the floor, and the floor and counter tops are both seen
    assert cloud[:, 2].min() > -0.02
    assert cloud[:, 3:].min() >= 0 and cloud[:, 3:].max() <= 1


def test_backprojection_of_a_plane_at_known_distance():
    xml = """
    <mujoco>
      <worldbody>
        <geom name="wall" type="box" pos="2.0 0 1" size="0.01 5 5" group="1"/>
        <body name="base" pos="0 0 0">
          <camera name="ego" pos="0 0 1.2" xyaxes="0 -1 0 0 0 1" fovy="80"/>
        </body>
      </worldbody>
    </mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    r = EgoRenderer(model, np.array([0], dtype=np.int16), ("wall",), size_px=64)
    frame = r.render(data, BasePose(0.0, 0.0, 0.0))
    r.close()
    np.testing.assert_allclose(frame.depth_m, 1.99, atol=1e-3)  # wall face at x = 1.99
    cloud = backproject(frame)
    assert len(cloud) == 64 * 64
    np.testing.assert_allclose(cloud[:, 0], 1.99, atol=1e-3)
    half_width = 1.99 * math.tan(math.radians(40))
    assert abs(cloud[:, 1].max() - half_width) < 0.05 and abs(cloud[:, 1].min() + half_width) < 0.05
    assert abs(cloud[:, 2].mean() - 1.2) < 1e-3
    assert frame.pixel_share("wall") == 1.0
    np.testing.assert_allclose(frame.K, intrinsics(64, 64, 80.0))


def test_two_pass_ego_frame_equals_mujocos_own_depth_and_segmentation(env_cache):
    # The ego frame reads depth and segmentation from one id-colour draw; MuJoCo's Renderer
    # draws each separately. The frames must be the same bits.
    env = env_cache(0, 0)
    env.reset()
    env.set_base_pose(BasePose(1.0, 2.0, 0.7))
    frame = env.render_ego()
    r = env._ego.renderer
    r.update_scene(env.mj_data, camera=env._ego.camera_id, scene_option=env._ego.option)
    r.enable_depth_rendering()
    depth = r.render().astype(np.float32)
    r.disable_depth_rendering()
    r.enable_segmentation_rendering()
    seg = r.render()
    r.disable_segmentation_rendering()
    depth[depth >= env.mj_model.vis.map.zfar * env.mj_model.stat.extent * 0.999] = np.inf
    geoms = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
    assert np.array_equal(frame.depth_m, depth)
    assert np.array_equal(frame.segmentation, env._ego._lut[geoms])


def test_frustum_culling_leaves_every_frame_bit_identical(env_cache):
    env = env_cache(7, 2)
    env.set_base_pose(BasePose(1.0, 1.0, 0.0))
    ego = env.render_ego() and env._ego
    assert ego.cull  # no reflections or shadows in these kitchens: culling is exact
    poses = (BasePose(1.2, 1.5, 0.3), BasePose(2.0, 2.5, -2.0), BasePose(1.5, 3.0, 1.6))
    for arm in ("current", "stowed"):  # the stowed arm leaves the base's big meshes to the vertex test
        for pose in poses:
            (culled,) = env.render_ego_at([pose], arm=arm)
            ego.cull = False
            try:
                (full,) = env.render_ego_at([pose], arm=arm)
            finally:
                ego.cull = True
            assert np.array_equal(culled.rgb, full.rgb) and np.array_equal(culled.depth_m, full.depth_m)
            assert np.array_equal(culled.segmentation, full.segmentation)


def test_a_stowed_arm_leaves_the_view_and_the_state(env_cache):
    env = env_cache(7, 2)
    env.set_base_pose(BasePose(1.2, 1.5, 0.3))
    state = env.get_state()
    (home,) = env.render_ego_at([BasePose(1.2, 1.5, 0.3)])
    (stowed,) = env.render_ego_at([BasePose(1.2, 1.5, 0.3)], arm="stowed")
    assert np.array_equal(env.get_state(), state)
    near_home = np.isfinite(home.depth_m) & (home.depth_m < 0.8)  # the gripper, right under the camera
    assert near_home.mean() > 0.01
    assert not (np.isfinite(stowed.depth_m) & (stowed.depth_m < 0.8)).any()
    with pytest.raises(ValueError, match=r"allowed: \['current', 'stowed'\]"):
        env.render_ego_at([BasePose(1.2, 1.5, 0.3)], arm="folded")


def test_a_tour_render_without_multisampling_differs_only_in_colour_along_edges(env_cache):
    env = env_cache(7, 2)
    m = env.mj_model
    vis_before = (m.vis.global_.offwidth, m.vis.global_.offheight, m.vis.quality.offsamples)
    poses = [BasePose(1.2, 1.5, 0.3), BasePose(2.0, 2.5, -2.0)]
    state = env.get_state()
    smooth = env.render_ego_at(poses, arm="stowed")
    aliased = env.render_ego_at(poses, arm="stowed", antialias=False)
    assert np.array_equal(env.get_state(), state)
    assert (m.vis.global_.offwidth, m.vis.global_.offheight, m.vis.quality.offsamples) == vis_before
    for a, b in zip(smooth, aliased, strict=True):
        assert np.array_equal(a.depth_m, b.depth_m) and np.array_equal(a.segmentation, b.segmentation)
        changed = (a.rgb != b.rgb).any(axis=2)
        assert 0 < changed.mean() < 0.2  # edges only
        diff = np.abs(a.rgb.astype(int) - b.rgb.astype(int))
        assert diff.mean() < 3.0
    # The episode's renderer is untouched: its frames are the same bits as before the tour's.
    again = env.render_ego_at(poses, arm="stowed")
    assert all(np.array_equal(a.rgb, b.rgb) for a, b in zip(smooth, again, strict=True))


def test_renderers_survive_a_reset_of_the_same_model(env_cache):
    env = env_cache(7, 2)
    env.render_ego()
    env.render_ego(antialias=False)
    ego, tour = env._ego, env._ego_aliased
    env.reset()
    assert env._ego is ego and env._ego_aliased is tour


def test_segmentation_alone_is_the_full_renders_and_leaves_the_state(env_cache):
    env = env_cache(7, 2)
    env.set_base_pose(BasePose(1.0, 1.0, 0.0))
    state = env.get_state()
    poses = [BasePose(1.2, 1.5, 0.3), BasePose(2.0, 2.5, -2.0)]
    for arm in ("current", "stowed"):
        full = env.render_ego_at(poses, arm=arm)
        alone = env.segment_ego_at(poses, arm=arm)
        for frame, seg in zip(full, alone, strict=True):
            assert seg.dtype == frame.segmentation.dtype and np.array_equal(seg, frame.segmentation)
    assert np.array_equal(env.get_state(), state)
