import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from ovmm.world.kitchen import build_kitchen
from ovmm.world.layouts import HELDOUT_LAYOUTS, LAYOUTS, TRAIN_LAYOUTS
from ovmm.world.styles import HELDOUT_STYLES, STYLES, TRAIN_STYLES

FIXTURE_TYPES = {"drawer", "door", "microwave", "stove", "sink"}


def test_same_layout_and_style_give_identical_xml():
    a = build_kitchen.__wrapped__(2, 1)
    b = build_kitchen.__wrapped__(2, 1)
    assert a.xml == b.xml
    assert a.static_boxes == b.static_boxes


def test_layouts_differ_and_styles_differ():
    xmls = {build_kitchen(i, 0).xml for i in LAYOUTS}
    assert len(xmls) == len(LAYOUTS)
    assert build_kitchen(0, 0).xml != build_kitchen(0, 3).xml


def test_split_sizes():
    assert len(TRAIN_LAYOUTS) == 5 and len(HELDOUT_LAYOUTS) == 5
    assert set(TRAIN_LAYOUTS).isdisjoint(HELDOUT_LAYOUTS)
    assert len(TRAIN_STYLES) >= 3 and len(HELDOUT_STYLES) >= 2
    assert set(TRAIN_STYLES) | set(HELDOUT_STYLES) == set(STYLES)


def test_shapes_cover_galley_l_u_island():
    assert {LAYOUTS[i].shape for i in LAYOUTS} == {"galley", "L", "U", "island"}


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_every_layout_compiles_with_every_fixture_type(layout):
    k = build_kitchen(layout, 0)
    model = mujoco.MjModel.from_xml_string(k.xml)
    assert {f.type for f in k.fixtures} >= FIXTURE_TYPES | {"object"}
    for f in k.fixtures:
        for _, j in f.joints:
            jid = model.joint(j.name).id
            assert model.jnt_limited[jid]
            np.testing.assert_allclose(model.jnt_range[jid], j.range)
    # disambiguation drawers: three top drawers of one run, outer two more than 1 m apart
    names = k.disambig_drawers
    assert len(names) == 3
    drawers = [k.fixture(n) for n in names]
    run = k.runs[drawers[0].run]
    left, right = (run.module_centres_m[d.module] for d in (drawers[0], drawers[2]))
    assert right - left > 1.0
    assert {o.name for o in k.fixtures_of("object")} == {"pot", "kettle", "mug"}


def test_moving_parts_never_collide_with_static_kitchen():
    k = build_kitchen(0, 0)
    root = ET.fromstring(k.xml)
    for g in root.iter("geom"):
        ct, ca = int(g.get("contype", 1)), int(g.get("conaffinity", 1))
        if g.get("name") == "floor":
            continue
        # kitchen geoms only ever touch conaffinity/contype bit 1 (the robot)
        assert ca in (0, 1) and ct in (0, 2, 4)


def test_unknown_layout_and_style_list_valid_ones():
    with pytest.raises(ValueError, match=r"valid layouts: \[0, 1"):
        build_kitchen(42, 0)
    with pytest.raises(ValueError, match=r"valid styles: \[0, 1"):
        build_kitchen(0, 42)


def test_a_layout_without_three_drawers_builds_and_only_the_disambiguation_tasks_refuse_it(monkeypatch):
    from dataclasses import replace

    from ovmm.world import layouts
    from ovmm.world.tasks import get_task

    # Layout 0 with its disambiguation run pointed at the south run, which has no drawers.
    monkeypatch.setitem(layouts.LAYOUTS, 99, replace(layouts.LAYOUTS[0], layout_id=99, disambig_run=1))
    try:
        k = build_kitchen(99, 0)
        assert k.disambig_drawers == () and k.fixtures_of("drawer")
        assert get_task("close_drawer", k).candidates()  # the other tasks are posed as ever
        with pytest.raises(ValueError, match="layout 99 has no run of three top drawers"):
            get_task("close_drawer_disambig_three", k).candidates()
    finally:
        build_kitchen.cache_clear()

