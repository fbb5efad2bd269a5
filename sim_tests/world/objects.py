"""Things on the ground, built from cuboids: people, cars, trees, walls; moving actors and static props.

A body's frame: x forward, y right, z down, origin on the ground under its centre. Sizes follow the
brief: a person fits 0.5 x 0.5 x 1.7 m, a car 4.5 x 1.8 x 1.5 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_tests.world.paths import TargetPath

RGB = tuple[int, int, int]

# corner order: bottom ring then top ring; faces index into it with outward normals in body axes
_UNIT_CORNERS = np.array(
    [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], float
)
FACES: tuple[tuple[tuple[int, int, int, int], tuple[float, float, float]], ...] = (
    ((4, 5, 6, 7), (0.0, 0.0, -1.0)),  # top (up = -z)
    ((0, 3, 2, 1), (0.0, 0.0, 1.0)),  # bottom
    ((1, 2, 6, 5), (1.0, 0.0, 0.0)),  # front
    ((0, 4, 7, 3), (-1.0, 0.0, 0.0)),  # back
    ((2, 3, 7, 6), (0.0, 1.0, 0.0)),  # right
    ((0, 1, 5, 4), (0.0, -1.0, 0.0)),  # left
)


@dataclass(frozen=True)
class BoxPart:
    """Cuboid of ``size_m`` (length along x, width along y, height) whose bottom is ``bottom_m`` above
    the ground, centred at ``centre_xy_m``; ``top_rgb`` colours the upward face (None = same)."""

    size_m: tuple[float, float, float]
    colour_rgb: RGB
    bottom_m: float = 0.0
    centre_xy_m: tuple[float, float] = (0.0, 0.0)
    top_rgb: RGB | None = None

    def corners_body(self) -> np.ndarray:
        """(8, 3) corners in the body frame (z down: the top ring has z = -(bottom + height))."""
        length, width, height = self.size_m
        c = _UNIT_CORNERS.copy()
        c[:, 0] = c[:, 0] * length / 2 + self.centre_xy_m[0]
        c[:, 1] = c[:, 1] * width / 2 + self.centre_xy_m[1]
        c[:, 2] = -(self.bottom_m + c[:, 2] * height)
        return c


@dataclass(frozen=True)
class Body:
    name: str
    parts: tuple[BoxPart, ...]

    @property
    def height_m(self) -> float:
        return max(p.bottom_m + p.size_m[2] for p in self.parts)


def person(
    shirt_rgb: RGB = (200, 40, 40), trousers_rgb: RGB = (40, 50, 90), skin_rgb: RGB = (205, 160, 130)
) -> Body:
    """Two legs, torso, two arms and a head: 0.5 m across the arms, 1.7 m tall."""
    r, g, b = shirt_rgb
    sleeve = (int(r * 0.85), int(g * 0.85), int(b * 0.85))
    return Body(
        "person",
        (
            BoxPart((0.20, 0.15, 0.84), trousers_rgb, centre_xy_m=(0.0, -0.09)),
            BoxPart((0.20, 0.15, 0.84), trousers_rgb, centre_xy_m=(0.0, 0.09)),
            BoxPart((0.28, 0.34, 0.60), shirt_rgb, bottom_m=0.84),
            BoxPart((0.14, 0.08, 0.58), sleeve, bottom_m=0.86, centre_xy_m=(0.0, -0.21)),
            BoxPart((0.14, 0.08, 0.58), sleeve, bottom_m=0.86, centre_xy_m=(0.0, 0.21)),
            BoxPart((0.22, 0.20, 0.26), skin_rgb, bottom_m=1.44, top_rgb=(50, 35, 25)),
        ),
    )


def car(paint_rgb: RGB = (30, 80, 170), glass_rgb: RGB = (35, 45, 55)) -> Body:
    wheels = tuple(
        BoxPart((0.66, 0.24, 0.62), (25, 25, 25), centre_xy_m=(x, y))
        for x in (-1.4, 1.4)
        for y in (-0.78, 0.78)
    )
    return Body(
        "car",
        (
            *wheels,
            BoxPart((4.5, 1.8, 0.78), paint_rgb, bottom_m=0.25),
            BoxPart((2.4, 1.6, 0.47), glass_rgb, bottom_m=1.03, centre_xy_m=(-0.25, 0.0), top_rgb=paint_rgb),
        ),
    )


def tree(canopy_m: float = 4.0, height_m: float = 6.0, canopy_depth_m: float = 2.5) -> Body:
    """A trunk with a box canopy: occludes a target that walks underneath."""
    return Body(
        "tree",
        (
            BoxPart((0.35, 0.35, height_m - canopy_depth_m), (90, 65, 40)),
            BoxPart(
                (canopy_m, canopy_m, canopy_depth_m),
                (45, 90, 35),
                bottom_m=height_m - canopy_depth_m,
                top_rgb=(60, 110, 45),
            ),
        ),
    )


def wall(
    length_m: float = 8.0, height_m: float = 2.5, thickness_m: float = 0.3, colour_rgb: RGB = (150, 140, 130)
) -> Body:
    return Body("wall", (BoxPart((thickness_m, length_m, height_m), colour_rgb, top_rgb=(120, 110, 100)),))


def slab(
    length_m: float,
    width_m: float,
    bottom_m: float,
    thickness_m: float = 0.6,
    colour_rgb: RGB = (130, 130, 125),
) -> Body:
    """An overhead slab on two thin pillars (bridge, roof, gantry): hides what passes beneath."""
    pillar = (110, 110, 105)
    return Body(
        "slab",
        (
            BoxPart((length_m, width_m, thickness_m), colour_rgb, bottom_m=bottom_m, top_rgb=(150, 150, 145)),
            BoxPart((0.4, 0.4, bottom_m), pillar, centre_xy_m=(0.0, -width_m / 2 + 0.2)),
            BoxPart((0.4, 0.4, bottom_m), pillar, centre_xy_m=(0.0, width_m / 2 - 0.2)),
        ),
    )


@dataclass(frozen=True)
class Placement:
    north_m: float
    east_m: float
    yaw_rad: float


def place(body: Body, where: Placement) -> list[np.ndarray]:
    """World NED corners (8, 3) of each part of ``body`` at ``where``."""
    c, s = math.cos(where.yaw_rad), math.sin(where.yaw_rad)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    offset = np.array([where.north_m, where.east_m, 0.0])
    return [p.corners_body() @ rot.T + offset for p in body.parts]


@dataclass(frozen=True)
class Actor:
    """A body moving along a path; ``hidden`` lists (start, end) times when it is removed from the
    world (end = inf: gone for good)."""

    body: Body
    path: TargetPath
    hidden: tuple[tuple[float, float], ...] = ()

    def present(self, t_s: float) -> bool:
        return not any(a <= t_s < b for a, b in self.hidden)

    def placement(self, t_s: float) -> Placement:
        st = self.path.state_at(t_s)
        return Placement(st.north_m, st.east_m, st.heading_rad)


@dataclass(frozen=True)
class Prop:
    """A static body (occluder, landmark)."""

    body: Body
    north_m: float
    east_m: float
    yaw_deg: float = 0.0

    @property
    def placement(self) -> Placement:
        return Placement(self.north_m, self.east_m, math.radians(self.yaw_deg))
