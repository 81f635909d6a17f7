"""The ten kitchen layouts: room size and counter runs of modules along walls or as an island.

Layouts 0-4 are the training layouts and 5-9 are held out. Each run is written as a string of
module codes, left to right as seen by a person facing the counter:

====  =====  =================================================================
code  width  module
====  =====  =================================================================
D     0.60   drawer stack (three drawers; tasks use the top one)
L     0.60   single-door base cabinet, hinge on the left
R     0.60   single-door base cabinet, hinge on the right
S     0.80   sink with a lever faucet
K     0.76   stove: cooktop with four burners, four knobs on the front
M     0.60   counter with a microwave on it
C     0.60   plain counter
N     0.30   narrow filler counter
====  =====  =================================================================

Every layout holds every fixture type, and one run (``disambig_run``) holds exactly three drawer
stacks whose outer two are more than 1 m apart, for the disambiguation tasks.
"""

from __future__ import annotations

from dataclasses import dataclass

TRAIN_LAYOUTS = (0, 1, 2, 3, 4)
HELDOUT_LAYOUTS = (5, 6, 7, 8, 9)

MODULE_WIDTH_M = {"D": 0.60, "L": 0.60, "R": 0.60, "S": 0.80, "K": 0.76, "M": 0.60, "C": 0.60,
                  "N": 0.30}
COUNTER_DEPTH_M = 0.60


@dataclass(frozen=True)
class RunSpec:
    """One straight counter run.

    ``wall`` is ``north`` / ``south`` / ``east`` / ``west`` (backed against that wall) or
    ``island``. ``offset_m`` is the distance along the wall from the corner on the viewer's left
    to the run's left end. For an island, ``island_xy_m`` is the world position of the run's left
    front corner and ``island_heading_rad`` the world direction of the viewer's right.
    """

    wall: str
    offset_m: float
    modules: str
    island_xy_m: tuple[float, float] | None = None
    island_heading_rad: float | None = None


@dataclass(frozen=True)
class LayoutSpec:
    """One kitchen layout: room size, runs, counter objects and the disambiguation run."""

    layout_id: int
    shape: str
    room_m: tuple[float, float]
    runs: tuple[RunSpec, ...]
    disambig_run: int
    # (object name, run index, module index): objects stand on that module's counter top.
    objects: tuple[tuple[str, int, int], ...]


LAYOUTS: dict[int, LayoutSpec] = {
    0: LayoutSpec(0, "galley", (5.0, 4.4),
                  (RunSpec("north", 0.5, "CDDDSC"), RunSpec("south", 0.7, "CKCMLN")),
                  0, (("pot", 1, 2), ("kettle", 0, 5), ("mug", 1, 0))),
    1: LayoutSpec(1, "L", (5.2, 5.0),
                  (RunSpec("north", 0.3, "CDCDCDS"), RunSpec("west", 0.7, "CKCMR")),
                  0, (("pot", 1, 0), ("kettle", 0, 0), ("mug", 1, 2))),
    2: LayoutSpec(2, "U", (5.4, 5.0),
                  (RunSpec("north", 0.7, "NDDDCN"), RunSpec("west", 0.4, "CKCM"),
                   RunSpec("east", 0.0, "CSCLC")),
                  0, (("pot", 1, 2), ("kettle", 2, 2), ("mug", 1, 0))),
    3: LayoutSpec(3, "island", (5.6, 5.6),
                  (RunSpec("north", 0.4, "CDSDCDC"),
                   RunSpec("island", 0.0, "CKCML", island_xy_m=(4.3, 2.0),
                           island_heading_rad=3.141592653589793)),
                  0, (("pot", 1, 0), ("kettle", 0, 0), ("mug", 1, 2))),
    4: LayoutSpec(4, "galley", (5.4, 4.6),
                  (RunSpec("north", 0.3, "DCDCDN"), RunSpec("south", 0.5, "LSCKMC")),
                  0, (("pot", 1, 2), ("kettle", 1, 5), ("mug", 0, 1))),
    5: LayoutSpec(5, "L", (5.2, 5.2),
                  (RunSpec("north", 0.3, "CSDDDC"), RunSpec("east", 0.7, "KCMLC")),
                  0, (("pot", 1, 1), ("kettle", 0, 0), ("mug", 1, 4))),
    6: LayoutSpec(6, "U", (5.6, 5.0),
                  (RunSpec("north", 0.7, "DSDCD"), RunSpec("west", 0.3, "CMC"),
                   RunSpec("east", 0.2, "CKCR")),
                  0, (("pot", 2, 0), ("kettle", 0, 3), ("mug", 1, 0))),
    7: LayoutSpec(7, "island", (5.8, 5.6),
                  (RunSpec("south", 0.6, "CDDDSC"),
                   RunSpec("island", 0.0, "CMCKR", island_xy_m=(1.6, 3.4),
                           island_heading_rad=0.0)),
                  0, (("pot", 1, 2), ("kettle", 0, 0), ("mug", 1, 0))),
    8: LayoutSpec(8, "galley", (4.8, 5.4),
                  (RunSpec("west", 0.4, "CDCDCD"), RunSpec("east", 0.5, "SCKMLC")),
                  0, (("pot", 1, 1), ("kettle", 1, 5), ("mug", 0, 0))),
    9: LayoutSpec(9, "L", (5.4, 5.2),
                  (RunSpec("north", 1.0, "RCDDNDC"), RunSpec("west", 0.7, "KCMS")),
                  0, (("pot", 1, 1), ("kettle", 0, 1), ("mug", 0, 6))),
}


def get_layout(layout_id: int) -> LayoutSpec:
    """Look a layout up by id, with an error that lists the valid ids."""
    if layout_id not in LAYOUTS:
        raise ValueError(
            f"unknown layout {layout_id!r}; valid layouts: {sorted(LAYOUTS)} "
            f"(train {list(TRAIN_LAYOUTS)}, held out {list(HELDOUT_LAYOUTS)})"
        )
    return LAYOUTS[layout_id]
