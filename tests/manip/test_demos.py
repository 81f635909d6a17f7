import json

import h5py
import numpy as np
import pytest

from manip.demos import BASE_POSE_DISTRIBUTION, generate_demos, merge_demos, sample_base_pose
from manip.experts import ActionNoise
from manip.obs import OBS_KEYS
from ovmm.world.geometry import BasePose

TASK = "turn_on_microwave"


def _demo_names(path):
    with h5py.File(path, "r") as f:
        return sorted(f["data"]), [(f["data"][n].attrs["layout"], f["data"][n].attrs["attempt"])
                                   for n in f["data"]]


def test_round_trip_and_resume(tmp_path):
    path = tmp_path / "demos.hdf5"
    counts = generate_demos([TASK], [0], 2, path, seed=3, progress=False)
    assert counts[f"{TASK}/0"][0] == 2
    with h5py.File(path, "r") as f:
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "OvmmKitchen" and env_args["env_kwargs"]["layout_ids"] == [0]
        assert json.loads(data.attrs["base_pose_distribution"]) == BASE_POSE_DISTRIBUTION
        assert sorted(data) == ["demo_0", "demo_1"]
        total = 0
        for name in data:
            g = data[name]
            n = int(g.attrs["num_samples"])
            total += n
            assert g["actions"].shape == (n, 10)
            assert g["states"].ndim == 2 and g["states"].shape[0] == n
            assert g["rewards"].shape == (n,) and g["dones"].shape == (n,) and g["dones"][-1] == 1
            assert set(g["obs"]) == set(OBS_KEYS)
            for key, width in OBS_KEYS.items():
                assert g["obs"][key].shape == (n, width)
            assert g.attrs["task"] == TASK and g.attrs["layout"] == 0
            assert g.attrs["instruction"] and g.attrs["target"].startswith("microwave")
            BasePose.from_dict(json.loads(g.attrs["base_pose"]))
        assert data.attrs["total"] == total
        masks = sorted(list(f["mask/train"][()]) + list(f["mask/valid"][()]))
        assert masks == [b"demo_0", b"demo_1"]
    before = _demo_names(path)
    generate_demos([TASK], [0], 2, path, seed=3, progress=False)  # nothing left to do
    assert _demo_names(path) == before
    generate_demos([TASK], [0], 3, path, seed=3, progress=False)
    names, keys = _demo_names(path)
    assert len(names) == 3 and len(set(keys)) == 3  # a new attempt, never a repeat


def test_start_poses_stay_in_the_stated_box():
    centre = BasePose(1.0, 2.0, 0.7)
    rng = np.random.default_rng(0)
    for _ in range(200):
        p = sample_base_pose(centre, rng)
        local = centre.to_base(np.array([[p.x_m, p.y_m]]))[0]
        assert np.all(np.abs(local) <= 0.05 + 1e-12)
        assert abs(p.heading_rad - 0.7) <= np.radians(5) + 1e-12


def test_noisy_demos_and_merge_derive_missing_keys(tmp_path):
    clean, noisy, merged = tmp_path / "a.hdf5", tmp_path / "b.hdf5", tmp_path / "m.hdf5"
    generate_demos([TASK], [0], 1, clean, seed=3, progress=False)
    generate_demos([TASK], [0], 1, noisy, seed=4, progress=False, noise=ActionNoise(0.2, 0.05))
    with pytest.raises(ValueError, match="action noise"):
        generate_demos([TASK], [0], 2, noisy, seed=4, progress=False)
    with h5py.File(clean, "a") as f:  # as in a file made before the latch was observed
        expected = f["data/demo_0/obs/target_latched"][()]
        del f["data/demo_0/obs/target_latched"]
    assert merge_demos([clean, noisy], merged) == {TASK: 2}
    with h5py.File(merged, "r") as f:
        data = f["data"]
        assert sorted(data) == ["demo_0", "demo_1"]
        assert np.array_equal(data["demo_0/obs/target_latched"][()], expected)
        assert json.loads(data["demo_1"].attrs["action_noise"]) == {"pos_std": 0.2, "rot_std": 0.05}
        assert data.attrs["total"] == sum(int(data[n].attrs["num_samples"]) for n in data)
        assert sorted(list(f["mask/train"][()]) + list(f["mask/valid"][()])) == [b"demo_0", b"demo_1"]
    with pytest.raises(FileExistsError):
        merge_demos([clean], merged)
    assert merge_demos([clean, noisy], tmp_path / "s.hdf5", skip={str(noisy): [TASK]}) == {TASK: 1}
