"""Procedural kitchen MJCF: counter runs of modules with articulated fixtures, from (layout, style).

Every module is built in its own frame: x to the right of a person facing the counter, y into
the counter (away from the room), z up, origin on the floor at the centre of the module's front
face. Moving parts (drawers, doors, knobs, the faucet lever) collide with the robot but not with
the static carcass they sit in, so a drawer can slide into a solid cabinet without jitter.
Generation is pure: the same ``(layout_id, style_id)`` gives byte-identical XML.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np

from ovmm.world.geometry import BasePose, wrap_angle
from ovmm.world.layouts import COUNTER_DEPTH_M, MODULE_WIDTH_M, LayoutSpec, RunSpec, get_layout
from ovmm.world.occupancy import DEFAULT_RESOLUTION_M, OccupancyMap
from ovmm.world.styles import Style, get_style

COUNTER_TOP_M = 0.92
WALL_HEIGHT_M = 2.4
WALL_THICKNESS_M = 0.10
DRAWER_TRAVEL_M = 0.40
DOOR_RANGE_RAD = math.pi / 2
MICROWAVE_DOOR_RANGE_RAD = 1.75
KNOB_RANGE_RAD = 2.8
LEVER_RANGE_RAD = 1.5

# Collision bits: the robot uses contype=conaffinity=1. Static and moving kitchen geoms both
# touch the robot, never each other.
_STATIC = {"contype": "2", "conaffinity": "1"}
_MOVING = {"contype": "4", "conaffinity": "1"}
_VISUAL = {"contype": "0", "conaffinity": "0"}
_GROUP = "1"  # robosuite's visual group: the ego camera renders only this group

DRAWER_LEVELS = {"top": (0.71, 0.87), "middle": (0.46, 0.69), "bottom": (0.12, 0.44)}
BURNERS = ("front_left", "front_right", "back_left", "back_right")
# Knob order on the stove front, left to right, and each burner's cooktop position (module frame).
_KNOB_X_M = {"back_left": -0.27, "front_left": -0.09, "front_right": 0.09, "back_right": 0.27}
_BURNER_XY_M = {"front_left": (-0.17, 0.16), "front_right": (0.17, 0.16),
                "back_left": (-0.17, 0.44), "back_right": (0.17, 0.44)}


@dataclass(frozen=True)
class JointSpec:
    """One articulated degree of freedom of a fixture."""

    name: str
    kind: str  # "slide" or "hinge"
    range: tuple[float, float]


@dataclass(frozen=True)
class FixtureSpec:
    """An articulated fixture (or a counter object) and where it stands in the world.

    ``front_xy_m`` is the centre of the module's front face on the floor; ``facing_heading_rad``
    is the heading of a robot that faces the fixture. ``joints`` and ``sites`` map a role
    (``"slide"``, ``"hinge"``, ``"button"``, ``"knob_front_left"``, ...) to MJCF names.
    """

    name: str
    type: str
    run: int
    module: int
    front_xy_m: tuple[float, float]
    facing_heading_rad: float
    width_m: float
    joints: tuple[tuple[str, JointSpec], ...] = ()
    sites: tuple[tuple[str, str], ...] = ()
    level: str = ""

    def joint(self, role: str) -> JointSpec:
        """The joint playing ``role``; the error lists the roles this fixture has."""
        for r, j in self.joints:
            if r == role:
                return j
        raise KeyError(f"fixture {self.name!r} has no joint {role!r}; it has {self.joint_roles}")

    def site(self, role: str) -> str:
        """The MJCF site name playing ``role``."""
        for r, s in self.sites:
            if r == role:
                return s
        raise KeyError(
            f"fixture {self.name!r} has no site {role!r}; it has {[r for r, _ in self.sites]}"
        )

    @property
    def joint_roles(self) -> list[str]:
        """Roles of this fixture's joints."""
        return [r for r, _ in self.joints]

    def to_dict(self) -> dict:
        """JSON-ready description."""
        return {
            "name": self.name,
            "type": self.type,
            "run": self.run,
            "module": self.module,
            "level": self.level,
            "front_xy_m": list(self.front_xy_m),
            "facing_heading_rad": self.facing_heading_rad,
            "width_m": self.width_m,
            "joints": {r: {"name": j.name, "kind": j.kind, "range": list(j.range)}
                       for r, j in self.joints},
            "sites": dict(self.sites),
        }


@dataclass(frozen=True)
class RunGeometry:
    """A counter run placed in the world: left front corner, direction of the viewer's right."""

    index: int
    origin_xy_m: tuple[float, float]
    right_heading_rad: float
    length_m: float
    module_centres_m: tuple[float, ...]  # distance from the left end to each module's centre

    @property
    def facing_heading_rad(self) -> float:
        """Heading of a robot facing this run."""
        return wrap_angle(self.right_heading_rad + math.pi / 2)

    def point_world(self, along_m: float, into_m: float) -> tuple[float, float]:
        """World xy of a point ``along_m`` from the left end and ``into_m`` behind the front."""
        c, s = math.cos(self.right_heading_rad), math.sin(self.right_heading_rad)
        ox, oy = self.origin_xy_m
        return ox + c * along_m - s * into_m, oy + s * along_m + c * into_m


@dataclass(frozen=True)
class Kitchen:
    """A generated kitchen: its MJCF and everything known about it without simulating."""

    layout_id: int
    style_id: int
    xml: str
    room_m: tuple[float, float]
    runs: tuple[RunGeometry, ...]
    fixtures: tuple[FixtureSpec, ...]
    # Oriented floor-plan boxes (cx, cy, half_x, half_y, yaw) of everything the base can hit.
    static_boxes: tuple[tuple[float, float, float, float, float], ...]
    #: The disambiguation run's three top drawers, left to right; empty when the layout has none.
    disambig_drawers: tuple[str, ...] = field(default=())

    def fixture(self, name: str) -> FixtureSpec:
        """A fixture by name; the error lists the valid names."""
        for f in self.fixtures:
            if f.name == name:
                return f
        raise KeyError(f"no fixture {name!r} in layout {self.layout_id}; "
                       f"fixtures: {[f.name for f in self.fixtures]}")

    def fixtures_of(self, fixture_type: str) -> list[FixtureSpec]:
        """All fixtures of one type, in generation order."""
        return [f for f in self.fixtures if f.type == fixture_type]

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """Room floor bounds (x_min, x_max, y_min, y_max)."""
        return 0.0, self.room_m[0], 0.0, self.room_m[1]

    @cached_property
    def occupancy(self) -> OccupancyMap:
        """Occupancy of the static kitchen at :data:`DEFAULT_RESOLUTION_M`."""
        return self.occupancy_at(DEFAULT_RESOLUTION_M)

    def occupancy_at(self, resolution_m: float) -> OccupancyMap:
        """Occupancy of the static kitchen at any resolution."""
        return OccupancyMap.from_boxes(self.bounds_m, list(self.static_boxes), resolution_m)

    def open_fixture_boxes(self, joint_values: dict[str, float]
                           ) -> list[tuple[float, float, float, float, float]]:
        """Floor-plan boxes of drawers and cabinet doors that stand open at ``joint_values``.

        An open drawer covers the floor in front of its module out to its front and handle; an
        open door is the panel (with its handle) swung about its hinge. Fixtures above the base's
        height (the microwave door) are left out.
        """
        boxes = []
        for f in self.fixtures:
            run = self.runs[f.run]
            centre = run.module_centres_m[f.module]
            if f.type == "drawer":
                q = joint_values.get(f.joint("slide").name, 0.0)
                if q > 0.005:
                    out = q + 0.06  # front panel and handle stand proud of the tray
                    cx, cy = run.point_world(centre, -out / 2)
                    boxes.append((cx, cy, f.width_m / 2, out / 2, run.right_heading_rad))
            elif f.type == "door":
                q = joint_values.get(f.joint("hinge").name, 0.0)
                if q > 0.01:
                    left = f.level == "left_hinge"
                    hinge_along = centre - f.width_m / 2 if left else centre + f.width_m / 2
                    sgn = 1.0 if left else -1.0
                    # the free edge, in (along, into) coordinates: swung out of the cabinet
                    mid_along = hinge_along + sgn * f.width_m / 2 * math.cos(q)
                    mid_into = -f.width_m / 2 * math.sin(q)
                    cx, cy = run.point_world(mid_along, mid_into)
                    yaw = run.right_heading_rad + (-sgn * q if left else sgn * q)
                    boxes.append((cx, cy, f.width_m / 2, 0.05, yaw))
        return boxes

    def occupancy_with_open(self, joint_values: dict[str, float]) -> OccupancyMap:
        """Occupancy of the kitchen with its drawers and doors at ``joint_values``."""
        extra = self.open_fixture_boxes(joint_values)
        if not extra:
            return self.occupancy
        return OccupancyMap.from_boxes(self.bounds_m, list(self.static_boxes) + extra,
                                       DEFAULT_RESOLUTION_M)


def _fmt(*values: float) -> str:
    return " ".join(f"{v:.9g}" for v in values)


def _rgba(rgb: tuple[float, float, float], a: float = 1.0) -> str:
    return _fmt(*rgb, a)


def _quat_z(yaw_rad: float) -> str:
    return _fmt(math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2))


class _Builder:
    """Accumulates MJCF elements for one kitchen."""

    def __init__(self, layout: LayoutSpec, style: Style):
        self.layout = layout
        self.style = style
        self.root = ET.Element("mujoco", model=f"ovmm_kitchen_l{layout.layout_id}")
        # Angles in radians, as robosuite's merged model uses; also right for the XML alone.
        ET.SubElement(self.root, "compiler", angle="radian")
        self.asset = ET.SubElement(self.root, "asset")
        self.worldbody = ET.SubElement(self.root, "worldbody")
        self.fixtures: list[FixtureSpec] = []
        self.static_boxes: list[tuple[float, float, float, float, float]] = []
        self.runs: list[RunGeometry] = []
        self._materials()

    # -- assets -----------------------------------------------------------------------------
    def _materials(self) -> None:
        st = self.style
        ET.SubElement(self.asset, "texture", name="sky", type="skybox", builtin="gradient",
                      rgb1="0.9 0.9 1", rgb2="0.3 0.35 0.4", width="64", height="64")
        ET.SubElement(self.asset, "texture", name="floor_tex", type="2d", builtin=st.floor_builtin,
                      rgb1=_fmt(*st.floor_rgb1), rgb2=_fmt(*st.floor_rgb2), width="128",
                      height="128")
        ET.SubElement(self.asset, "material", name="floor_mat", texture="floor_tex",
                      texrepeat="8 8", texuniform="true", specular="0.1", shininess="0.1")
        ET.SubElement(self.asset, "texture", name="counter_tex", type="2d",
                      builtin=st.counter_builtin, rgb1=_fmt(*st.counter_rgb1),
                      rgb2=_fmt(*st.counter_rgb2), width="64", height="64")
        ET.SubElement(self.asset, "material", name="counter_mat", texture="counter_tex",
                      texrepeat="2 2", specular="0.3", shininess="0.3")
        flat = {
            "wall_mat": st.wall_rgb, "front_mat": st.front_rgb, "handle_mat": st.handle_rgb,
            "appliance_mat": st.appliance_rgb, "dark_mat": (0.08, 0.08, 0.09),
            "burner_mat": (0.25, 0.25, 0.26), "metal_mat": (0.70, 0.71, 0.73),
            "glass_mat": (0.10, 0.12, 0.14), "button_mat": (0.20, 0.65, 0.30),
            "pot_mat": (0.55, 0.56, 0.58), "kettle_mat": (0.75, 0.20, 0.15),
            "mug_mat": (0.20, 0.35, 0.75), "carcass_mat": tuple(0.85 * c for c in st.front_rgb),
        }
        for name, rgb in flat.items():
            ET.SubElement(self.asset, "material", name=name, rgba=_rgba(rgb), specular="0.2",
                          shininess="0.2")

    # -- primitives -------------------------------------------------------------------------
    @staticmethod
    def _geom(parent: ET.Element, name: str, kind: str, size, pos, material: str,
              collision: dict, **extra) -> ET.Element:
        attrs = {"name": name, "type": kind, "size": _fmt(*size), "pos": _fmt(*pos),
                 "material": material, "group": _GROUP, **collision}
        attrs.update({k: str(v) for k, v in extra.items()})
        return ET.SubElement(parent, "geom", attrs)

    @staticmethod
    def _inertial(body: ET.Element, pos, mass_kg: float, half_extent_m) -> None:
        """Explicit inertia for a moving body (robosuite computes inertia from group 0 only)."""
        hx, hy, hz = half_extent_m
        diag = (mass_kg / 3 * (hy**2 + hz**2), mass_kg / 3 * (hx**2 + hz**2),
                mass_kg / 3 * (hx**2 + hy**2))
        ET.SubElement(body, "inertial", pos=_fmt(*pos), mass=_fmt(mass_kg),
                      diaginertia=_fmt(*diag))

    def _box(self, parent, name, centre, half, material, collision=_STATIC, **extra):
        return self._geom(parent, name, "box", half, centre, material, collision, **extra)

    def _static_box_world(self, run: RunGeometry, along_m: float, into_m: float,
                          half_along_m: float, half_into_m: float) -> None:
        cx, cy = run.point_world(along_m, into_m)
        self.static_boxes.append((cx, cy, half_along_m, half_into_m, run.right_heading_rad))

    # -- room -------------------------------------------------------------------------------
    def room(self) -> None:
        w, d = self.layout.room_m
        ET.SubElement(self.worldbody, "light", name="sun", directional="true", pos=_fmt(w / 2, d / 2, 4),
                      dir="-0.3 -0.2 -1", diffuse="0.75 0.75 0.75", specular="0.1 0.1 0.1",
                      castshadow="false")
        ET.SubElement(self.worldbody, "light", name="fill", directional="true",
                      pos=_fmt(w / 2, d / 2, 4), dir="0.3 0.4 -1", diffuse="0.35 0.35 0.35",
                      specular="0 0 0", castshadow="false")
        self._geom(self.worldbody, "floor", "plane", (w / 2 + 0.5, d / 2 + 0.5, 0.05),
                   (w / 2, d / 2, 0), "floor_mat", {"contype": "1", "conaffinity": "1"})
        t, h = WALL_THICKNESS_M / 2, WALL_HEIGHT_M / 2
        walls = {
            "north": ((w / 2, d + t, h), (w / 2 + 2 * t, t, h)),
            "south": ((w / 2, -t, h), (w / 2 + 2 * t, t, h)),
            "east": ((w + t, d / 2, h), (t, d / 2, h)),
            "west": ((-t, d / 2, h), (t, d / 2, h)),
        }
        for name, (centre, half) in walls.items():
            self._box(self.worldbody, f"wall_{name}", centre, half, "wall_mat")
            self.static_boxes.append((centre[0], centre[1], half[0], half[1], 0.0))

    # -- runs -------------------------------------------------------------------------------
    def place_run(self, index: int, spec: RunSpec) -> RunGeometry:
        w, d = self.layout.room_m
        depth = COUNTER_DEPTH_M
        length = sum(MODULE_WIDTH_M[c] for c in spec.modules)
        if spec.wall == "north":
            origin, heading = (spec.offset_m, d - depth), 0.0
        elif spec.wall == "south":
            origin, heading = (w - spec.offset_m, depth), math.pi
        elif spec.wall == "east":
            origin, heading = (w - depth, d - spec.offset_m), -math.pi / 2
        elif spec.wall == "west":
            origin, heading = (depth, spec.offset_m), math.pi / 2
        elif spec.wall == "island":
            if spec.island_xy_m is None or spec.island_heading_rad is None:
                raise ValueError(f"layout {self.layout.layout_id} run {index}: an island run "
                                 "needs island_xy_m and island_heading_rad")
            origin, heading = spec.island_xy_m, spec.island_heading_rad
        else:
            raise ValueError(f"layout {self.layout.layout_id} run {index}: unknown wall "
                             f"{spec.wall!r}; valid: north, south, east, west, island")
        centres, s = [], 0.0
        for code in spec.modules:
            centres.append(s + MODULE_WIDTH_M[code] / 2)
            s += MODULE_WIDTH_M[code]
        run = RunGeometry(index, (float(origin[0]), float(origin[1])), heading, length,
                          tuple(centres))
        self.runs.append(run)
        return run

    def module(self, run: RunGeometry, m: int, code: str) -> None:
        width = MODULE_WIDTH_M[code]
        cx, cy = run.point_world(run.module_centres_m[m], 0.0)
        name = f"r{run.index}m{m}"
        body = ET.SubElement(self.worldbody, "body", name=name, pos=_fmt(cx, cy, 0.0),
                             quat=_quat_z(run.right_heading_rad))
        self._static_box_world(run, run.module_centres_m[m], COUNTER_DEPTH_M / 2, width / 2,
                               COUNTER_DEPTH_M / 2 + 0.01)
        ctx = _ModuleCtx(run, m, name, width, (cx, cy), body)
        {"D": self._drawers, "L": self._door, "R": self._door, "S": self._sink,
         "K": self._stove, "M": self._microwave, "C": self._plain, "N": self._plain}[code](
            ctx, code)

    # -- module pieces ----------------------------------------------------------------------
    def _slab(self, ctx: _ModuleCtx) -> None:
        self._box(ctx.body, f"{ctx.name}__slab", (0, 0.29, COUNTER_TOP_M - 0.02),
                  (ctx.width / 2, 0.31, 0.02), "counter_mat")

    def _solid_carcass(self, ctx: _ModuleCtx, front_gap_m: float = 0.02) -> None:
        w = ctx.width
        self._box(ctx.body, f"{ctx.name}__toe", (0, 0.33, 0.05), (w / 2, 0.27, 0.05), "dark_mat")
        body_depth = COUNTER_DEPTH_M - front_gap_m
        self._box(ctx.body, f"{ctx.name}__carcass", (0, front_gap_m + body_depth / 2, 0.49),
                  (w / 2, body_depth / 2, 0.39), "carcass_mat")

    def _fixture(self, ctx: _ModuleCtx, name: str, ftype: str, joints=(), sites=(),
                 level: str = "") -> None:
        self.fixtures.append(FixtureSpec(
            name=name, type=ftype, run=ctx.run.index, module=ctx.m,
            front_xy_m=ctx.front_xy, facing_heading_rad=ctx.run.facing_heading_rad,
            width_m=ctx.width, joints=tuple(joints), sites=tuple(sites), level=level))

    def _handle_bar(self, parent, prefix: str, centre, horizontal: bool, length_m: float) -> None:
        x, y, z = centre
        half = (length_m / 2, 0.011, 0.011) if horizontal else (0.011, 0.011, length_m / 2)
        self._box(parent, f"{prefix}__handle", (x, y, z), half, "handle_mat", _MOVING)
        for sgn in (-1, 1):
            off = sgn * (length_m / 2 - 0.02)
            px, pz = (x + off, z) if horizontal else (x, z + off)
            self._box(parent, f"{prefix}__post{'ab'[sgn > 0]}", (px, y / 2, pz),
                      (0.007, abs(y) / 2, 0.007), "handle_mat", _MOVING)

    def _plain(self, ctx: _ModuleCtx, code: str) -> None:
        self._solid_carcass(ctx, front_gap_m=0.0)
        self._slab(ctx)

    def _drawers(self, ctx: _ModuleCtx, code: str) -> None:
        self._solid_carcass(ctx)
        self._slab(ctx)
        w = ctx.width
        for level, (z0, z1) in DRAWER_LEVELS.items():
            fname = f"drawer_r{ctx.run.index}m{ctx.m}_{level}"
            h = z1 - z0
            body = ET.SubElement(ctx.body, "body", name=fname, pos=_fmt(0, 0, (z0 + z1) / 2))
            self._inertial(body, (0, 0.2, 0), 2.0, (w / 2, 0.22, h / 2))
            jname = f"{fname}_slide"
            ET.SubElement(body, "joint", name=jname, type="slide", axis="0 -1 0",
                          range=_fmt(0, DRAWER_TRAVEL_M), limited="true", damping="8",
                          frictionloss="0.5", armature="0.05")
            self._box(body, f"{fname}__front", (0, 0.01, 0), (w / 2 - 0.008, 0.01, h / 2),
                      "front_mat", _MOVING)
            self._handle_bar(body, fname, (0, -0.04, h / 2 - 0.05 if level == "bottom" else 0),
                             True, 0.22)
            tray_half_y = 0.21
            self._box(body, f"{fname}__tray_bottom", (0, 0.02 + tray_half_y, -h / 2 + 0.02),
                      (w / 2 - 0.03, tray_half_y, 0.006), "carcass_mat", _MOVING)
            for sgn, side in ((-1, "l"), (1, "r")):
                self._box(body, f"{fname}__tray_{side}",
                          (sgn * (w / 2 - 0.03), 0.02 + tray_half_y, -0.01),
                          (0.006, tray_half_y, h / 2 - 0.03), "carcass_mat", _MOVING)
            self._box(body, f"{fname}__tray_back", (0, 0.02 + 2 * tray_half_y, -0.01),
                      (w / 2 - 0.03, 0.006, h / 2 - 0.03), "carcass_mat", _MOVING)
            site = f"{fname}_handle"
            hz = h / 2 - 0.05 if level == "bottom" else 0.0
            ET.SubElement(body, "site", name=site, pos=_fmt(0, -0.04, hz), size="0.01",
                          rgba="1 0 0 0", group="3")
            self._fixture(ctx, fname, "drawer",
                          joints=[("slide", JointSpec(jname, "slide", (0.0, DRAWER_TRAVEL_M)))],
                          sites=[("handle", site)], level=level)

    def _door(self, ctx: _ModuleCtx, code: str) -> None:
        w, n = ctx.width, ctx.name
        self._box(ctx.body, f"{n}__toe", (0, 0.33, 0.05), (w / 2, 0.27, 0.05), "dark_mat")
        parts = {
            "side_l": ((-(w / 2 - 0.01), 0.31, 0.49), (0.01, 0.29, 0.39)),
            "side_r": ((w / 2 - 0.01, 0.31, 0.49), (0.01, 0.29, 0.39)),
            "back": ((0, 0.59, 0.49), (w / 2, 0.01, 0.39)),
            "bottom": ((0, 0.31, 0.11), (w / 2, 0.29, 0.01)),
            "top": ((0, 0.31, 0.87), (w / 2, 0.29, 0.01)),
            "shelf": ((0, 0.32, 0.49), (w / 2 - 0.02, 0.27, 0.01)),
        }
        for part, (centre, half) in parts.items():
            self._box(ctx.body, f"{n}__{part}", centre, half, "carcass_mat")
        self._slab(ctx)
        left = code == "L"
        fname = f"door_r{ctx.run.index}m{ctx.m}"
        sgn = 1.0 if left else -1.0  # +x from a left hinge, -x from a right hinge
        body = ET.SubElement(ctx.body, "body", name=fname, pos=_fmt(-sgn * w / 2, 0, 0))
        self._inertial(body, (sgn * w / 2, 0.01, 0.49), 3.0, (w / 2, 0.01, 0.37))
        jname = f"{fname}_hinge"
        ET.SubElement(body, "joint", name=jname, type="hinge",
                      axis="0 0 -1" if left else "0 0 1", range=_fmt(0, DOOR_RANGE_RAD),
                      limited="true", damping="1.0", frictionloss="0.2", armature="0.02")
        self._box(body, f"{fname}__panel", (sgn * (w / 2 - 0.004), 0.01, 0.49),
                  (w / 2 - 0.006, 0.01, 0.37), "front_mat", _MOVING)
        hx = sgn * (w - 0.06)
        self._handle_bar(body, fname, (hx, -0.04, 0.68), False, 0.20)
        site = f"{fname}_handle"
        ET.SubElement(body, "site", name=site, pos=_fmt(hx, -0.04, 0.68), size="0.01",
                      rgba="1 0 0 0", group="3")
        self._fixture(ctx, fname, "door",
                      joints=[("hinge", JointSpec(jname, "hinge", (0.0, DOOR_RANGE_RAD)))],
                      sites=[("handle", site)], level="left_hinge" if left else "right_hinge")

    def _microwave(self, ctx: _ModuleCtx, code: str) -> None:
        self._solid_carcass(ctx, front_gap_m=0.0)
        self._slab(ctx)
        fname = f"microwave_r{ctx.run.index}m{ctx.m}"
        mw = ET.SubElement(ctx.body, "body", name=fname, pos=_fmt(0, 0.09, COUNTER_TOP_M))
        parts = {
            "bottom": ((0, 0.19, 0.01), (0.26, 0.19, 0.01)),
            "top": ((0, 0.19, 0.29), (0.26, 0.19, 0.01)),
            "back": ((0, 0.37, 0.15), (0.26, 0.01, 0.15)),
            "side_l": ((-0.25, 0.19, 0.15), (0.01, 0.19, 0.14)),
            "side_r": ((0.25, 0.19, 0.15), (0.01, 0.19, 0.14)),
            "partition": ((0.12, 0.19, 0.15), (0.01, 0.19, 0.14)),
            "panel": ((0.19, 0.01, 0.15), (0.07, 0.01, 0.13)),
        }
        for part, (centre, half) in parts.items():
            self._box(mw, f"{fname}__{part}", centre, half, "appliance_mat")
        self._box(mw, f"{fname}__display", (0.19, -0.001, 0.23), (0.05, 0.001, 0.025),
                  "glass_mat", _VISUAL)
        self._box(mw, f"{fname}__button", (0.19, -0.008, 0.10), (0.03, 0.008, 0.02),
                  "button_mat")
        button_site = f"{fname}_button"
        ET.SubElement(mw, "site", name=button_site, pos=_fmt(0.19, -0.016, 0.10), size="0.01",
                      rgba="1 0 0 0", group="3")
        door = ET.SubElement(mw, "body", name=f"{fname}_door", pos=_fmt(-0.26, 0, 0))
        self._inertial(door, (0.19, -0.01, 0.15), 1.0, (0.19, 0.01, 0.14))
        jname = f"{fname}_door_hinge"
        ET.SubElement(door, "joint", name=jname, type="hinge", axis="0 0 -1",
                      range=_fmt(0, MICROWAVE_DOOR_RANGE_RAD), limited="true", damping="0.5",
                      frictionloss="0.1", armature="0.01")
        self._box(door, f"{fname}__door_panel", (0.1875, -0.01, 0.15), (0.1875, 0.01, 0.14),
                  "appliance_mat", _MOVING)
        self._box(door, f"{fname}__door_window", (0.17, -0.021, 0.15), (0.13, 0.001, 0.10),
                  "glass_mat", _VISUAL)
        self._box(door, f"{fname}__door_handle", (0.34, -0.04, 0.15), (0.01, 0.01, 0.09),
                  "handle_mat", _MOVING)
        door_site = f"{fname}_door_handle"
        ET.SubElement(door, "site", name=door_site, pos=_fmt(0.34, -0.04, 0.15), size="0.01",
                      rgba="1 0 0 0", group="3")
        self._fixture(ctx, fname, "microwave",
                      joints=[("door", JointSpec(jname, "hinge",
                                                 (0.0, MICROWAVE_DOOR_RANGE_RAD)))],
                      sites=[("button", button_site), ("door_handle", door_site)])

    def _stove(self, ctx: _ModuleCtx, code: str) -> None:
        self._solid_carcass(ctx)
        self._slab(ctx)
        fname = f"stove_r{ctx.run.index}m{ctx.m}"
        top = COUNTER_TOP_M
        self._box(ctx.body, f"{fname}__cooktop", (0, 0.30, top + 0.006), (0.34, 0.27, 0.006),
                  "dark_mat")
        for burner, (bx, by) in _BURNER_XY_M.items():
            self._geom(ctx.body, f"{fname}__burner_{burner}", "cylinder", (0.075, 0.004),
                       (bx, by, top + 0.014), "burner_mat", _VISUAL)
        self._box(ctx.body, f"{fname}__knob_panel", (0, 0.01, 0.80), (ctx.width / 2 - 0.01, 0.01,
                                                                       0.06), "appliance_mat")
        joints, sites = [], []
        for burner, kx in _KNOB_X_M.items():
            kname = f"{fname}_knob_{burner}"
            knob = ET.SubElement(ctx.body, "body", name=kname, pos=_fmt(kx, 0, 0.80))
            self._inertial(knob, (0, -0.02, 0), 0.05, (0.024, 0.02, 0.024))
            jname = f"{kname}_hinge"
            ET.SubElement(knob, "joint", name=jname, type="hinge", axis="0 -1 0",
                          range=_fmt(0, KNOB_RANGE_RAD), limited="true", damping="0.05",
                          frictionloss="0.02", armature="0.002")
            self._geom(knob, f"{fname}__knob_{burner}", "cylinder", (0.024, 0.016),
                       (0, -0.016, 0), "handle_mat", _MOVING, quat="0.7071068 0.7071068 0 0")
            self._box(knob, f"{fname}__knob_{burner}_grip", (0, -0.036, 0), (0.006, 0.006, 0.02),
                      "handle_mat", _MOVING)
            site = f"{kname}_site"
            ET.SubElement(knob, "site", name=site, pos="0 -0.036 0", size="0.01",
                          rgba="1 0 0 0", group="3")
            joints.append((f"knob_{burner}", JointSpec(jname, "hinge", (0.0, KNOB_RANGE_RAD))))
            sites.append((f"knob_{burner}", site))
            sites.append((f"burner_{burner}", f"{fname}_burner_{burner}_site"))
            bx, by = _BURNER_XY_M[burner]
            ET.SubElement(ctx.body, "site", name=f"{fname}_burner_{burner}_site",
                          pos=_fmt(bx, by, top + 0.02), size="0.01", rgba="1 0 0 0", group="3")
        self._fixture(ctx, fname, "stove", joints=joints, sites=sites)

    def _sink(self, ctx: _ModuleCtx, code: str) -> None:
        w, n, top = ctx.width, ctx.name, COUNTER_TOP_M
        self._box(ctx.body, f"{n}__toe", (0, 0.33, 0.05), (w / 2, 0.27, 0.05), "dark_mat")
        self._box(ctx.body, f"{n}__carcass", (0, 0.31, 0.39), (w / 2, 0.29, 0.29), "carcass_mat")
        self._box(ctx.body, f"{n}__front", (0, 0.01, 0.79), (w / 2, 0.01, 0.09), "carcass_mat")
        slab = {"slab_front": ((0, 0.03, top - 0.02), (w / 2, 0.05, 0.02)),
                "slab_back": ((0, 0.52, top - 0.02), (w / 2, 0.08, 0.02)),
                "slab_l": ((-(w / 2 - 0.06), 0.26, top - 0.02), (0.06, 0.18, 0.02)),
                "slab_r": ((w / 2 - 0.06, 0.26, top - 0.02), (0.06, 0.18, 0.02))}
        for part, (centre, half) in slab.items():
            self._box(ctx.body, f"{n}__{part}", centre, half, "counter_mat")
        fname = f"sink_r{ctx.run.index}m{ctx.m}"
        basin = {"basin_bottom": ((0, 0.26, 0.70), (w / 2 - 0.12, 0.18, 0.01)),
                 "basin_front": ((0, 0.085, 0.80), (w / 2 - 0.12, 0.005, 0.10)),
                 "basin_back": ((0, 0.435, 0.80), (w / 2 - 0.12, 0.005, 0.10)),
                 "basin_l": ((-(w / 2 - 0.125), 0.26, 0.80), (0.005, 0.18, 0.10)),
                 "basin_r": ((w / 2 - 0.125, 0.26, 0.80), (0.005, 0.18, 0.10))}
        for part, (centre, half) in basin.items():
            self._box(ctx.body, f"{fname}__{part}", centre, half, "metal_mat")
        self._geom(ctx.body, f"{fname}__column", "cylinder", (0.022, 0.14), (0, 0.52, top + 0.14),
                   "metal_mat", _STATIC)
        self._geom(ctx.body, f"{fname}__spout", "capsule", (0.015, 0.09), (0, 0.43, top + 0.25),
                   "metal_mat", _STATIC, quat="0.7071068 0.7071068 0 0")
        lever = ET.SubElement(ctx.body, "body", name=f"{fname}_lever", pos=_fmt(0, 0.52, top + 0.30))
        self._inertial(lever, (0, -0.04, 0.01), 0.1, (0.025, 0.06, 0.015))
        jname = f"{fname}_lever_hinge"
        ET.SubElement(lever, "joint", name=jname, type="hinge", axis="0 0 1",
                      range=_fmt(-LEVER_RANGE_RAD, LEVER_RANGE_RAD), limited="true",
                      damping="0.1", frictionloss="0.05", armature="0.002")
        self._geom(lever, f"{fname}__lever_hub", "cylinder", (0.025, 0.012), (0, 0, 0),
                   "metal_mat", _MOVING)
        self._geom(lever, f"{fname}__lever", "capsule", (0.01, 0.05), (0, -0.06, 0.01),
                   "metal_mat", _MOVING, quat="0.7071068 0.7071068 0 0")
        site = f"{fname}_lever_tip"
        ET.SubElement(lever, "site", name=site, pos="0 -0.10 0.01", size="0.01", rgba="1 0 0 0",
                      group="3")
        self._fixture(ctx, fname, "sink",
                      joints=[("lever", JointSpec(jname, "hinge",
                                                  (-LEVER_RANGE_RAD, LEVER_RANGE_RAD)))],
                      sites=[("lever", site)])

    # -- counter objects --------------------------------------------------------------------
    def counter_object(self, name: str, run: RunGeometry, m: int) -> None:
        x, y = run.point_world(run.module_centres_m[m], 0.30)
        body = ET.SubElement(self.worldbody, "body", name=f"obj_{name}",
                             pos=_fmt(x, y, COUNTER_TOP_M), quat=_quat_z(run.right_heading_rad))
        p = f"{name}"
        if name == "pot":
            self._geom(body, f"{p}__body", "cylinder", (0.11, 0.06), (0, 0, 0.06), "pot_mat", _STATIC)
            for sgn in (-1, 1):
                self._box(body, f"{p}__grip{'ab'[sgn > 0]}", (sgn * 0.14, 0, 0.10),
                          (0.03, 0.015, 0.008), "dark_mat")
        elif name == "kettle":
            self._geom(body, f"{p}__body", "cylinder", (0.08, 0.09), (0, 0, 0.09), "kettle_mat",
                       _STATIC)
            self._geom(body, f"{p}__spout", "capsule", (0.015, 0.05), (-0.1, 0, 0.12),
                       "kettle_mat", _STATIC, quat="0.8660254 0 -0.5 0")
            self._box(body, f"{p}__grip", (0, 0, 0.21), (0.06, 0.012, 0.012), "dark_mat")
        elif name == "mug":
            self._geom(body, f"{p}__body", "cylinder", (0.04, 0.05), (0, 0, 0.05), "mug_mat",
                       _STATIC)
            self._box(body, f"{p}__grip", (0.05, 0, 0.05), (0.012, 0.006, 0.03), "mug_mat")
        else:
            raise ValueError(f"unknown counter object {name!r}; valid: pot, kettle, mug")
        self.fixtures.append(FixtureSpec(
            name=name, type="object", run=run.index, module=m,
            front_xy_m=run.point_world(run.module_centres_m[m], 0.0),
            facing_heading_rad=run.facing_heading_rad, width_m=MODULE_WIDTH_M["C"]))


@dataclass
class _ModuleCtx:
    run: RunGeometry
    m: int
    name: str
    width: float
    front_xy: tuple[float, float]
    body: ET.Element


def _check_overlaps(layout: LayoutSpec, runs: list[RunGeometry]) -> None:
    """Refuse a layout whose runs overlap or leave the room (a bug in the table, not user input)."""
    w, d = layout.room_m
    polys = []
    for run in runs:
        corners = [run.point_world(a, b) for a, b in
                   ((0, 0), (run.length_m, 0), (run.length_m, COUNTER_DEPTH_M),
                    (0, COUNTER_DEPTH_M))]
        arr = np.array(corners)
        if (arr[:, 0] < -1e-6).any() or (arr[:, 0] > w + 1e-6).any() or \
                (arr[:, 1] < -1e-6).any() or (arr[:, 1] > d + 1e-6).any():
            raise ValueError(f"layout {layout.layout_id}: run {run.index} leaves the room")
        polys.append(arr)
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            a, b = polys[i], polys[j]
            if (a[:, 0].max() - 1e-6 > b[:, 0].min() and b[:, 0].max() - 1e-6 > a[:, 0].min()
                    and a[:, 1].max() - 1e-6 > b[:, 1].min()
                    and b[:, 1].max() - 1e-6 > a[:, 1].min()):
                raise ValueError(f"layout {layout.layout_id}: runs {i} and {j} overlap")


@lru_cache(maxsize=32)
def build_kitchen(layout_id: int, style_id: int) -> Kitchen:
    """Generate the kitchen for ``(layout_id, style_id)``; deterministic and cached."""
    layout = get_layout(layout_id)
    style = get_style(style_id)
    b = _Builder(layout, style)
    b.room()
    for i, spec in enumerate(layout.runs):
        run = b.place_run(i, spec)
        for m, code in enumerate(spec.modules):
            b.module(run, m, code)
    _check_overlaps(layout, b.runs)
    for name, r, m in layout.objects:
        b.counter_object(name, b.runs[r], m)
    ET.indent(b.root)
    xml = ET.tostring(b.root, encoding="unicode")
    drawers = [f for f in b.fixtures if f.type == "drawer" and f.level == "top"
               and f.run == layout.disambig_run]
    drawers.sort(key=lambda f: f.module)
    if len(drawers) != 3:  # the kitchen is still a kitchen; only the disambiguation tasks need them
        drawers = []
    return Kitchen(layout_id=layout_id, style_id=style_id, xml=xml, room_m=layout.room_m,
                   runs=tuple(b.runs), fixtures=tuple(b.fixtures),
                   static_boxes=tuple(b.static_boxes),
                   disambig_drawers=tuple(f.name for f in drawers))


def facing_pose(fixture: FixtureSpec, kitchen: Kitchen, standoff_m: float,
                lateral_m: float = 0.0) -> BasePose:
    """Base pose facing a fixture's module, ``standoff_m`` in front of the counter front.

    ``lateral_m`` shifts the pose to the viewer's right along the run.
    """
    run = kitchen.runs[fixture.run]
    along = run.module_centres_m[fixture.module] + lateral_m
    x, y = run.point_world(along, -standoff_m)
    return BasePose(x, y, run.facing_heading_rad)
