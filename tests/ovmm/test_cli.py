import json

import pytest

from ovmm.cli import main
from ovmm.world.tasks import TASKS


def test_tasks_lists_every_task_with_an_example(capsys):
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    for name in TASKS:
        assert name in out
    assert "next to the pot" in out


def test_scene_writes_images_and_json(tmp_path):
    out = tmp_path / "scene"
    assert main(["scene", "close_drawer_disambig", "--layout", "6", "--style", "3", "--out", str(out)]) == 0
    for name in ("topdown.png", "ego.png", "occupancy.png", "scene.json"):
        assert (out / name).stat().st_size > 0
    scene = json.loads((out / "scene.json").read_text())
    assert scene["layout"] == 6 and scene["style"] == 3
    assert scene["target_pixel_share_at_oracle"] >= 0.005
    assert set(scene["oracle_poses"]) == {scene["instance"]["target"], *scene["instance"]["others"]}
    assert scene["occupancy"]["resolution_m"] == 0.02
    assert {f["type"] for f in scene["fixtures"]} >= {"drawer", "door", "microwave", "stove", "sink"}


@pytest.mark.parametrize(
    "argv, message",
    [
        (["scene", "open_fridge", "--out", "x"], "valid tasks: ['close_drawer'"),
        (["scene", "close_drawer", "--layout", "11", "--out", "x"], "valid layouts: [0, 1, 2"),
        (["scene", "close_drawer", "--style", "abc", "--out", "x"], "valid styles: [0, 1, 2, 3, 4]"),
    ],
)
def test_bad_input_names_the_valid_values(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["train", "placer", "--help"], ["eval", "placer", "--help"],
                                  ["data", "placement", "--help"], ["train", "pointbert", "--help"]])
def test_training_and_evaluation_commands_reach_their_modules(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_quiet_by_default_and_verbose_lets_robosuite_speak():
    import os
    import subprocess
    import sys

    code = "import ovmm, robosuite"
    env = {k: v for k, v in os.environ.items() if k != "OVMM_VERBOSE"}
    quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    loud = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**env, "OVMM_VERBOSE": "1"})
    assert quiet.returncode == 0 and loud.returncode == 0
    assert "private macro file" not in quiet.stderr + quiet.stdout
    assert "private macro file" in loud.stderr + loud.stdout
