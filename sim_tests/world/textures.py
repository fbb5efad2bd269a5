"""Procedural, seamlessly tiling ground texture (grass, dirt, roads, footpaths, bushes, stones).

Everything is generated from a seed; no image files. Pixel (col, row) of the texture covers ground
point north = extent/2 - row * res, east = -extent/2 + col * res, and the texture repeats with
period ``extent_m`` in both directions.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

GRASS = np.array([72, 112, 46], dtype=np.float32)
DRY_GRASS = np.array([138, 132, 78], dtype=np.float32)
DIRT = np.array([118, 96, 70], dtype=np.float32)
ASPHALT = (92, 93, 98)
PATH = (165, 150, 125)


@dataclass(frozen=True)
class GroundSpec:
    """What to generate; roads run north-south at ``roads_east_m`` and east-west at ``roads_north_m``."""

    extent_m: float = 160.0
    res_m_px: float = 0.05
    seed: int = 0
    roads_east_m: tuple[float, ...] = (0.0,)
    roads_north_m: tuple[float, ...] = (-40.0,)
    road_width_m: float = 7.0
    footpaths_east_m: tuple[float, ...] = (-14.0,)
    footpath_width_m: float = 2.0
    bushes: int = 120
    stones: int = 400

    @property
    def size_px(self) -> int:
        return round(self.extent_m / self.res_m_px)


@dataclass(frozen=True)
class GroundTexture:
    spec: GroundSpec
    image_rgb: np.ndarray  # (size, size, 3) uint8

    def texture_to_ground(self, tile_north: int = 0, tile_east: int = 0) -> np.ndarray:
        """3x3 affine taking texture (col, row, 1) of tile (tile_north, tile_east) to (north, east, 1)."""
        s = self.spec
        half = s.extent_m / 2.0
        return np.array(
            [
                [0.0, -s.res_m_px, half + tile_north * s.extent_m],
                [s.res_m_px, 0.0, -half + tile_east * s.extent_m],
                [0.0, 0.0, 1.0],
            ]
        )


def _periodic_noise(rng: np.random.Generator, size_px: int, cells: int) -> np.ndarray:
    """Smooth noise in [0, 1) that tiles with period ``size_px``: cubic upsampling of a wrapped grid."""
    grid = rng.random((cells, cells)).astype(np.float32)
    pad = 2
    padded = np.pad(grid, pad, mode="wrap")
    scale = size_px / cells
    big = cv2.resize(padded, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
    off = round(pad * scale)
    return big[off : off + size_px, off : off + size_px]


def _fbm(rng: np.random.Generator, size_px: int, base_cells: int, octaves: int) -> np.ndarray:
    total = np.zeros((size_px, size_px), np.float32)
    amp, norm = 1.0, 0.0
    cells = base_cells
    for _ in range(octaves):
        if cells >= size_px // 2:
            break
        total += amp * _periodic_noise(rng, size_px, cells)
        norm += amp
        amp *= 0.5
        cells *= 2
    return total / norm


def _upsample_periodic(img: np.ndarray, size_px: int) -> np.ndarray:
    pad = 2
    padded = np.pad(img, ((pad, pad), (pad, pad), (0, 0)), mode="wrap")
    scale = size_px / img.shape[0]
    big = cv2.resize(padded, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
    off = round(pad * scale)
    return np.ascontiguousarray(big[off : off + size_px, off : off + size_px])


def _paint_strip(
    img: np.ndarray, centre_px: float, width_px: float, colour: tuple[int, int, int], vertical: bool
) -> None:
    """Axis-aligned strip across the whole (periodic) tile."""
    n = img.shape[0]
    idx = np.arange(round(centre_px - width_px / 2), round(centre_px + width_px / 2)) % n
    if vertical:
        img[:, idx] = colour
    else:
        img[idx, :] = colour


def _dashes(img: np.ndarray, spec: GroundSpec, centre_px: float, vertical: bool) -> None:
    """Dashed white centre line: 3 m dash, 3 m gap, 0.15 m wide."""
    n = img.shape[0]
    w = max(1, round(0.15 / spec.res_m_px))
    period = max(2, round(6.0 / spec.res_m_px))
    on = np.flatnonzero(np.arange(n) % period < period // 2)
    cols = (np.arange(w) + round(centre_px - w / 2)) % n
    if vertical:
        img[np.ix_(on, cols)] = (225, 225, 215)
    else:
        img[np.ix_(cols, on)] = (225, 225, 215)


def _off_road(spec: GroundSpec) -> Callable[[tuple[int, int]], bool]:
    """Predicate: texture pixel (col, row) is clear of roads and footpaths (with a 1 m verge)."""
    n, half, res = spec.size_px, spec.extent_m / 2.0, spec.res_m_px
    cols = [((e + half) / res, spec.road_width_m / 2 + 1.0) for e in spec.roads_east_m]
    cols += [((e + half) / res, spec.footpath_width_m / 2 + 1.0) for e in spec.footpaths_east_m]
    rows = [((half - nn) / res, spec.road_width_m / 2 + 1.0) for nn in spec.roads_north_m]

    def near(x: float, bands: list[tuple[float, float]]) -> bool:
        return any(abs((x - c + n / 2) % n - n / 2) < m / res for c, m in bands)

    return lambda p: not near(p[0], cols) and not near(p[1], rows)


def _generate(spec: GroundSpec) -> np.ndarray:
    rng = np.random.default_rng(spec.seed)
    n = spec.size_px
    low = max(64, n // 4)  # colour varies slowly: mix it at a quarter of the resolution
    cells = max(4, round(spec.extent_m / 20.0))  # 20 m blotches
    t1 = np.clip((_fbm(rng, low, cells, 5) - 0.45) * 6.0, 0.0, 1.0)[..., None]
    t2 = np.clip((_fbm(rng, low, cells * 2, 3) - 0.55) * 5.0, 0.0, 1.0)[..., None]
    colour = GRASS * (1 - t1) + DRY_GRASS * t1
    colour = colour * (1 - t2) + DIRT * t2
    colour *= 0.8 + 0.4 * _fbm(rng, low, cells * 8, 2)[..., None]
    out = _upsample_periodic(np.clip(colour, 0, 255).astype(np.uint8), n)
    half = spec.extent_m / 2.0
    for east in spec.footpaths_east_m:
        _paint_strip(out, (east + half) / spec.res_m_px, spec.footpath_width_m / spec.res_m_px, PATH, True)
    for east in spec.roads_east_m:
        c = (east + half) / spec.res_m_px
        _paint_strip(out, c, spec.road_width_m / spec.res_m_px, ASPHALT, True)
        _dashes(out, spec, c, vertical=True)
    for north in spec.roads_north_m:
        r = (half - north) / spec.res_m_px
        _paint_strip(out, r, spec.road_width_m / spec.res_m_px, ASPHALT, False)
        _dashes(out, spec, r, vertical=False)
    clear = _off_road(spec)
    for _ in range(spec.bushes):
        centre = (int(rng.integers(n)), int(rng.integers(n)))
        if not clear(centre):
            continue
        radius = max(2, round(rng.uniform(0.4, 1.8) / spec.res_m_px))
        g = rng.uniform(0.55, 0.8)
        bush = (int(40 * g), int(85 * g), int(30 * g))
        for dx in (-n, 0, n):  # draw wrapped copies so the tile stays seamless
            for dy in (-n, 0, n):
                cv2.circle(out, (centre[0] + dx, centre[1] + dy), radius, bush, -1, cv2.LINE_AA)
    for _ in range(spec.stones):
        centre = (int(rng.integers(n)), int(rng.integers(n)))
        if not clear(centre):
            continue
        axes = (max(1, round(rng.uniform(0.05, 0.25) / spec.res_m_px)), max(1, round(0.08 / spec.res_m_px)))
        v = int(rng.uniform(140, 200))
        cv2.ellipse(out, centre, axes, float(rng.uniform(0, 180)), 0, 360, (v, v, v - 10), -1, cv2.LINE_AA)
    grain = rng.integers(-9, 10, size=(n, n, 1), dtype=np.int16)
    return np.clip(out.astype(np.int16) + grain, 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=4)
def ground_texture(spec: GroundSpec = GroundSpec()) -> GroundTexture:
    """The texture for ``spec`` (cached: generating the default 3200 px tile takes about a second)."""
    if spec.size_px < 64:
        raise ValueError(f"ground texture of {spec.size_px} px is too small")
    image = _generate(spec)
    image.setflags(write=False)
    return GroundTexture(spec, image)
