"""Render the drone camera's view of the world and the target's ground truth.

Ground: one ``cv2.warpPerspective`` of the tiling texture by the ground-plane homography; above the
horizon, sky. Bodies: flat-shaded cuboid faces (back faces culled, clipped at a near plane) drawn
far to near, faces larger than ``TILE_M`` drawn as tiles of that size (sorted by its centre, a 60 m
wall's face was "farther" than a person 3 m in front of it and painted over them), with sun shadows
on the ground. A label image drawn alongside tells which body owns
each pixel, which gives the target's visible fraction (occlusion) exactly.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import cv2
import numpy as np

from sim_tests.world.camera import CameraPose, CameraRig, DronePose
from sim_tests.world.objects import FACES, Actor, Body, Prop, place
from sim_tests.world.textures import GroundSpec, GroundTexture, ground_texture
from tracker.types import Box

FACE_INDEX = np.array([idx for idx, _ in FACES])  # (6, 4) corner indices
NEAR_M = 0.05
# Faces are sorted by the distance to their centre: one side of a large face lies far nearer than
# that. Split into tiles of at most this size, a face sorts right against a body more than about a
# tile away from it (people and cars stay whole).
TILE_M = 1.0
SHIFT = 4  # sub-pixel bits for OpenCV polygon drawing
HORIZON_MARGIN = 0.01  # rays closer than ~0.6 deg to the horizon count as sky
SKY_TOP_RGB = np.array([120, 160, 215], np.float32)
SKY_HORIZON_RGB = np.array([200, 210, 222], np.float32)
SUN_TOWARDS_NED = np.array([0.35, 0.45, 0.82])  # direction sunlight travels (down, to the north-east)
SHADOW_GAIN = 0.62
VISIBLE_MIN, OCCLUDED_BELOW = 0.9, 0.1
DEFAULT_GROUND = GroundSpec()


class TruthState(enum.StrEnum):
    VISIBLE = "visible"  # >= 90 % of the silhouette seen
    PARTIAL = "partial"  # partly occluded or cut by the image border
    OCCLUDED = "occluded"  # < 10 % visible because something is in front
    OUT_OF_FRAME = "out_of_frame"  # outside the image or behind the camera
    GONE = "gone"  # removed from the world by the script
    TOO_SMALL = "too_small"  # projects to less than about one pixel


@dataclass(frozen=True)
class TargetTruth:
    """Ground truth for one actor in one frame.

    ``box`` is the full silhouette's bounding box clipped to the image (None unless VISIBLE or
    PARTIAL, as in tracking benchmarks); ``visible_box`` bounds the pixels actually seen.
    ``visible_fraction`` = seen pixels / silhouette pixels inside the image; ``in_frame_fraction`` =
    silhouette area inside the image / whole silhouette area. ``distance_m`` is from the camera to the
    actor's centre.
    """

    state: TruthState
    box: Box | None
    visible_box: Box | None
    visible_fraction: float
    in_frame_fraction: float
    distance_m: float
    position_ned_m: tuple[float, float, float]
    heading_rad: float
    speed_m_s: float

    @property
    def visible(self) -> bool:
        return self.box is not None


@dataclass(frozen=True)
class RenderedFrame:
    image_rgb: np.ndarray
    t_s: float
    truth: TargetTruth
    distractors: tuple[TargetTruth, ...]
    camera: CameraPose


def _tiles(quad: np.ndarray) -> list[np.ndarray] | None:
    """A face (4 corners in order, NED m) as tiles of at most ``TILE_M`` a side, None when it is
    that small already."""
    along, across = quad[1] - quad[0], quad[3] - quad[0]
    n = math.ceil(float(np.linalg.norm(along)) / TILE_M)
    m = math.ceil(float(np.linalg.norm(across)) / TILE_M)
    if n <= 1 and m <= 1:
        return None
    tiles = []
    for i in range(n):
        for j in range(m):
            a0, a1, b0, b1 = i / n, (i + 1) / n, j / m, (j + 1) / m
            tiles.append(
                np.array(
                    [quad[0] + a * along + c * across for a, c in ((a0, b0), (a1, b0), (a1, b1), (a0, b1))]
                )
            )
    return tiles


@dataclass(frozen=True)
class _Face:
    depth_m: float
    pts_px: np.ndarray  # (k, 2) float
    colour: tuple[int, int, int]
    label: int


def _clip_near(poly_cam: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon against z >= NEAR_M."""
    out = []
    n = len(poly_cam)
    for i in range(n):
        a, b = poly_cam[i], poly_cam[(i + 1) % n]
        ina, inb = a[2] >= NEAR_M, b[2] >= NEAR_M
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def _fixed(pts_px: np.ndarray) -> np.ndarray:
    return np.round(pts_px * (1 << SHIFT)).astype(np.int32).reshape(-1, 1, 2)


def _clip_halfplane(poly: np.ndarray, coeff: np.ndarray, keep_below: float) -> np.ndarray:
    """Clip a 2-D polygon to a*u + b*v + c <= keep_below."""
    out = []
    vals = poly @ coeff[:2] + coeff[2] - keep_below
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        va, vb = vals[i], vals[(i + 1) % n]
        if va <= 0:
            out.append(a)
        if (va <= 0) != (vb <= 0):
            out.append(a + (va / (va - vb)) * (b - a))
    return np.array(out) if out else np.zeros((0, 2))


class World:
    """A textured ground plane, one tracked target, optional look-alike distractors and props."""

    def __init__(
        self,
        target: Actor,
        distractors: tuple[Actor, ...] = (),
        props: tuple[Prop, ...] = (),
        ground: GroundSpec | GroundTexture = DEFAULT_GROUND,
        shadows: bool = True,
    ) -> None:
        self.target = target
        self.distractors = tuple(distractors)
        self.props = tuple(props)
        self.ground = ground if isinstance(ground, GroundTexture) else ground_texture(ground)
        self.shadows = shadows
        sun = SUN_TOWARDS_NED / np.linalg.norm(SUN_TOWARDS_NED)
        self._sun = sun
        self._buffers: dict[tuple[str, int, int], np.ndarray] = {}

    def _scratch(self, name: str, h: int, w: int) -> np.ndarray:
        """A zeroed (h, w) uint8 buffer reused between frames (fresh large arrays cost page faults)."""
        buf = self._buffers.get((name, h, w))
        if buf is None:
            buf = self._buffers[(name, h, w)] = np.zeros((h, w), np.uint8)
        else:
            buf.fill(0)
        return buf

    # ------------------------------------------------------------------ public
    def render(
        self,
        t_s: float,
        drone: DronePose,
        rig: CameraRig,
        gimbal_pitch_deg: float = 0.0,
        gimbal_yaw_deg: float = 0.0,
    ) -> RenderedFrame:
        values = (
            t_s,
            *drone.position_ned_m,
            drone.roll_rad,
            drone.pitch_rad,
            drone.yaw_rad,
            gimbal_pitch_deg,
            gimbal_yaw_deg,
        )
        if not all(math.isfinite(v) for v in values):
            raise ValueError(
                f"cannot render a non-finite pose/time: t={t_s} {drone} "
                f"gimbal {gimbal_pitch_deg}, {gimbal_yaw_deg}"
            )
        cam = rig.pose(drone, gimbal_pitch_deg, gimbal_yaw_deg)
        k = cam.intrinsics
        img = self._ground(cam)
        label = self._scratch("label", k.height_px, k.width_px)
        bodies = self._bodies(t_s)
        if self.shadows:
            self._draw_shadows(img, cam, [corners for _, corners, _ in bodies])
        faces: list[_Face] = []
        for lab, corners, body in bodies:
            faces.extend(self._faces(cam, body, corners, lab))
        faces.sort(key=lambda f: -f.depth_m)
        for f in faces:
            pts = _fixed(f.pts_px)
            cv2.fillConvexPoly(img, pts, f.colour, cv2.LINE_AA, SHIFT)
            cv2.fillConvexPoly(label, pts, f.label, cv2.LINE_8, SHIFT)
        truth = self._truth(t_s, cam, self.target, 1, label, bodies)
        extra = tuple(self._truth(t_s, cam, a, 2 + i, label, bodies) for i, a in enumerate(self.distractors))
        return RenderedFrame(img, t_s, truth, extra, cam)

    # ------------------------------------------------------------------ ground and sky
    def _ground(self, cam: CameraPose) -> np.ndarray:
        k = cam.intrinsics
        w, h = k.width_px, k.height_px
        coeff = cam.ray_down_coefficients()
        corners = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
        ground_poly = _clip_halfplane(corners, -coeff, -HORIZON_MARGIN)  # ray down >= margin
        if cam.centre_ned_m[2] >= 0.0 or len(ground_poly) < 3:
            return self._sky(cam, np.zeros((h, w, 3), np.uint8), corners)
        # Choose the texture tile under the view so that the cheap constant border usually suffices.
        spec = self.ground.spec
        hinv = np.linalg.inv(cam.ground_homography())
        g = np.column_stack([ground_poly, np.ones(len(ground_poly))]) @ hinv.T
        ne = g[:, :2] / g[:, 2:3]
        mid = ne.mean(axis=0)
        tile = np.round(mid / spec.extent_m).astype(int)
        half = spec.extent_m / 2.0
        inside = np.all(np.abs(ne - tile * spec.extent_m) < half - spec.res_m_px)
        hmat = cam.ground_homography() @ self.ground.texture_to_ground(int(tile[0]), int(tile[1]))
        border = cv2.BORDER_CONSTANT if inside else cv2.BORDER_WRAP
        img = cv2.warpPerspective(
            self.ground.image_rgb, hmat, (w, h), flags=cv2.INTER_LINEAR, borderMode=border
        )
        sky_poly = _clip_halfplane(corners, coeff, HORIZON_MARGIN)
        if len(sky_poly) >= 3:
            self._sky(cam, img, sky_poly)
        return img

    @staticmethod
    def _sky(cam: CameraPose, img: np.ndarray, poly: np.ndarray) -> np.ndarray:
        """Fill ``poly`` with a vertical sky gradient (haze at the horizon)."""
        h = img.shape[0]
        mask = np.zeros(img.shape[:2], np.uint8)  # rare: only views that show the horizon
        cv2.fillConvexPoly(mask, _fixed(poly), 255, cv2.LINE_8, SHIFT)
        x, y, bw, bh = cv2.boundingRect(mask)
        if bw == 0 or bh == 0:
            return img
        frac = (np.arange(y, y + bh, dtype=np.float32) / max(h - 1, 1))[:, None]
        rows = (SKY_TOP_RGB * (1 - frac) + SKY_HORIZON_RGB * frac).astype(np.uint8)  # (bh, 3)
        sky = np.broadcast_to(rows[:, None, :], (bh, bw, 3))
        roi = img[y : y + bh, x : x + bw]
        m = mask[y : y + bh, x : x + bw] > 0
        roi[m] = sky[m]
        return img

    # ------------------------------------------------------------------ bodies
    def _bodies(self, t_s: float) -> list[tuple[int, list[np.ndarray], Body]]:
        out: list[tuple[int, list[np.ndarray], Body]] = []
        actors = [(1, self.target), *((2 + i, a) for i, a in enumerate(self.distractors))]
        for lab, actor in actors:
            if actor.present(t_s):
                out.append((lab, place(actor.body, actor.placement(t_s)), actor.body))
        base = 2 + len(self.distractors)
        for i, prop in enumerate(self.props):
            out.append((min(base + i, 255), place(prop.body, prop.placement), prop.body))
        return out

    def _faces(self, cam: CameraPose, body: Body, corners: list[np.ndarray], lab: int) -> list[_Face]:
        faces: list[_Face] = []
        centre = cam.centre_ned_m
        k = cam.intrinsics
        for part, pc in zip(body.parts, corners):
            pcam = cam.to_camera(pc)
            if np.all(pcam[:, 2] < NEAR_M):
                continue
            all_front = bool(np.all(pcam[:, 2] >= NEAR_M))
            uv = cam.project_camera(pcam) if all_front else None
            if uv is not None and (
                uv[:, 0].max() < 0
                or uv[:, 1].max() < 0
                or uv[:, 0].min() > k.width_px
                or uv[:, 1].min() > k.height_px
            ):
                continue  # wholly outside the image
            quads = pc[FACE_INDEX]  # (6, 4, 3)
            fc = quads.mean(axis=1)
            normals = fc - pc.mean(axis=0)
            normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
            facing = np.einsum("ij,ij->i", normals, centre - fc) > 0
            shade = 0.55 + 0.45 * np.clip(-normals @ self._sun, 0.0, None)
            depth = np.linalg.norm(fc - centre, axis=1)
            for f in np.flatnonzero(facing):
                top = normals[f, 2] < -0.9
                base = np.array(part.top_rgb if top and part.top_rgb else part.colour_rgb, np.float32)
                r, g, b = (int(c) for c in np.clip(base * shade[f], 0, 255))
                tiles = _tiles(quads[f])
                if tiles is None:  # small: the whole face
                    if uv is not None:
                        pts = uv[FACE_INDEX[f]]
                    else:
                        poly = _clip_near(pcam[FACE_INDEX[f]])
                        if len(poly) < 3:
                            continue
                        pts = cam.project_camera(poly)
                    faces.append(_Face(float(depth[f]), pts, (r, g, b), lab))
                    continue
                for tile in tiles:
                    poly = _clip_near(cam.to_camera(tile))
                    if len(poly) >= 3:
                        tile_depth = float(np.linalg.norm(tile.mean(axis=0) - centre))
                        faces.append(_Face(tile_depth, cam.project_camera(poly), (r, g, b), lab))
        return faces

    def _draw_shadows(self, img: np.ndarray, cam: CameraPose, all_corners: list[list[np.ndarray]]) -> None:
        mask = self._scratch("shadow", img.shape[0], img.shape[1])
        drawn = False
        for corners in all_corners:
            for pc in corners:
                s = -pc[:, 2] / self._sun[2]  # distance along the sun ray to z = 0
                ground = pc + s[:, None] * self._sun
                hull = cv2.convexHull(ground[:, :2].astype(np.float32)).reshape(-1, 2)
                poly3 = np.column_stack([hull, np.zeros(len(hull))])
                poly = _clip_near(cam.to_camera(poly3))
                if len(poly) >= 3:
                    cv2.fillConvexPoly(mask, _fixed(cam.project_camera(poly)), 255, cv2.LINE_8, SHIFT)
                    drawn = True
        if not drawn:
            return
        x, y, bw, bh = cv2.boundingRect(mask)
        if bw and bh:
            roi = img[y : y + bh, x : x + bw]
            m = mask[y : y + bh, x : x + bw] > 0
            roi[m] = (roi[m] * SHADOW_GAIN).astype(np.uint8)

    # ------------------------------------------------------------------ truth
    def _truth(
        self,
        t_s: float,
        cam: CameraPose,
        actor: Actor,
        lab: int,
        label: np.ndarray,
        bodies: list[tuple[int, list[np.ndarray], Body]],
    ) -> TargetTruth:
        where = actor.placement(t_s)
        st = actor.path.state_at(t_s)
        pos = (where.north_m, where.east_m, -actor.body.height_m / 2)
        dist = float(np.linalg.norm(np.array(pos) - cam.centre_ned_m))

        def result(
            state: TruthState, box: Box | None = None, vbox: Box | None = None, v: float = 0.0, f: float = 0.0
        ) -> TargetTruth:
            return TargetTruth(state, box, vbox, v, f, dist, pos, st.heading_rad, st.speed_m_s)

        if not actor.present(t_s):
            return result(TruthState.GONE)
        k = cam.intrinsics
        corners = next(c for b_lab, c, _ in bodies if b_lab == lab)
        hulls = self._part_hulls(cam, corners)
        if not hulls:
            return result(TruthState.OUT_OF_FRAME)
        frame = np.array([[0, 0], [k.width_px, 0], [k.width_px, k.height_px], [0, k.height_px]], np.float32)
        total = sum(abs(cv2.contourArea(hh)) for hh in hulls)
        inside = sum(cv2.intersectConvexConvex(hh, frame)[0] for hh in hulls)
        f = float(inside / total) if total > 0 else 0.0
        pts = np.concatenate(hulls)
        x0, y0 = np.clip(pts.min(axis=0), 0, [k.width_px, k.height_px])
        x1, y1 = np.clip(pts.max(axis=0), 0, [k.width_px, k.height_px])
        if f < 0.05 or x1 - x0 < 1e-3 or y1 - y0 < 1e-3:
            return result(TruthState.OUT_OF_FRAME, f=f)
        if total < 1.0:
            return result(TruthState.TOO_SMALL, f=f)
        box = Box(float(x0), float(y0), float(x1 - x0), float(y1 - y0))
        ix0, iy0 = math.floor(x0), math.floor(y0)
        ix1, iy1 = math.ceil(x1), math.ceil(y1)
        alone = np.zeros((iy1 - iy0 + 1, ix1 - ix0 + 1), np.uint8)
        for hh in hulls:
            cv2.fillConvexPoly(alone, _fixed(hh - [ix0, iy0]), 1, cv2.LINE_8, SHIFT)
        seen = label[iy0 : iy1 + 1, ix0 : ix1 + 1] == lab
        n_alone = int(np.count_nonzero(alone[: seen.shape[0], : seen.shape[1]]))
        n_seen = int(np.count_nonzero(seen))
        v = min(1.0, n_seen / n_alone) if n_alone else 0.0
        vbox = None
        if n_seen:
            bx, by, bw, bh = cv2.boundingRect(seen.astype(np.uint8))
            vbox = Box(float(ix0 + bx), float(iy0 + by), float(bw), float(bh))
        if v < OCCLUDED_BELOW:
            return result(TruthState.OCCLUDED, None, vbox, v, f)
        state = TruthState.VISIBLE if v >= VISIBLE_MIN and f >= VISIBLE_MIN else TruthState.PARTIAL
        return result(state, box, vbox, v, f)

    @staticmethod
    def _part_hulls(cam: CameraPose, corners: list[np.ndarray]) -> list[np.ndarray]:
        """Image-plane convex hull of each part (near-clipped), float32 (k, 2)."""
        hulls = []
        for pc in corners:
            pcam = cam.to_camera(pc)
            if np.all(pcam[:, 2] >= NEAR_M):
                pts = cam.project_camera(pcam)
            else:
                polys = [_clip_near(pcam[idx]) for idx in FACE_INDEX]
                front = [cam.project_camera(p) for p in polys if len(p) >= 3]
                if not front:
                    continue
                pts = np.concatenate(front)
            hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2)
            if len(hull) >= 3:
                hulls.append(hull)
        return hulls
