import json
import math

import cv2
import numpy as np
import torch

from manip.basin import CELL_PX, MARGIN_PX, basin, basin_width_m, grid_offsets_m, offset_pose
from manip.bc.checkpoint import save_checkpoint
from manip.bc.config import CONFIGS
from manip.bc.data import Normaliser
from manip.bc.model import BCTransformer
from ovmm.world.geometry import BasePose


def test_grid_and_offsets():
    assert np.allclose(grid_offsets_m(0.1, 0.4), np.arange(-4, 5) * 0.1)
    assert np.allclose(grid_offsets_m(0.1, 0.05), [-0.05, 0.05])
    p = offset_pose(BasePose(1.0, 2.0, math.pi / 2), 0.1, 0.2, math.radians(15))
    assert np.allclose([p.x_m, p.y_m, p.heading_rad], [0.8, 2.1, math.pi / 2 + math.radians(15)])


def test_basin_width():
    rate = np.zeros((5, 5))
    rate[1:4, 2] = 1.0  # x run of 3 cells through the centre
    rate[2, 2:5] = 1.0  # y run of 3 cells starting at the centre
    assert basin_width_m(rate, 0.1, 0, (2, 2)) == 0.3
    assert basin_width_m(rate, 0.1, 1, (2, 2)) == 0.3
    assert basin_width_m(np.zeros((3, 3)), 0.1, 0, (1, 1)) == 0.0


def test_tiny_basin_writes_json_and_heatmap(tmp_path):
    cfg = CONFIGS["tiny"]
    torch.manual_seed(0)
    norm = Normaliser(np.zeros(cfg.obs_dim), np.ones(cfg.obs_dim), np.zeros(7), np.full(7, 0.1))
    save_checkpoint(tmp_path / "p.pt", BCTransformer(cfg), norm, 0, "0" * 64)
    out = basin("close_drawer", 0, tmp_path / "p.pt", tmp_path / "basin", spacing_m=0.1, extent_m=0.05,
                headings_deg=(0,))
    saved = json.loads((tmp_path / "basin" / "basin.json").read_text())
    assert saved["offsets_m"] == out["offsets_m"] == [-0.05, 0.05]
    rate = np.array(saved["headings"]["0"]["success_rate"])
    assert rate.shape == (2, 2) and ((rate >= 0) & (rate <= 1)).all()
    assert len(saved["cells"]) == 4 and {"width_x_m", "width_y_m"} <= set(saved["headings"]["0"])
    img = cv2.imread(str(tmp_path / "basin" / "basin.png"))
    side = MARGIN_PX + 2 * CELL_PX + 20  # two offsets a side
    assert img is not None and img.shape == (side, side, 3)
    # The cell of offset (+x, +y) is drawn top left, coloured by its rate (BGR red -> green).
    r = rate[1, 1]
    np.testing.assert_array_equal(img[MARGIN_PX + 2, MARGIN_PX + 2],
                                  [int(60 + 40 * r), int(60 + 170 * r), int(220 * (1 - r) + 30)])
