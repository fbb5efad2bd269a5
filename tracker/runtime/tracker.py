"""The T-SiamTPN single-object tracker (spec §7–§8, paper Algorithms 1–3) plus lost / re-acquire.

Frames are RGB uint8 arrays H×W×3 (convert OpenCV's BGR before calling). Boxes are (x, y, w, h) in
pixels of the frame. Per frame the tracker crops the search region around its state, runs the
backend, blends the score with a Hanning window, decodes and maps the best box back to the image,
clips it, then smooths (Alg. 1), corrects (Alg. 2) and updates the dynamic templates (Alg. 3) as the
config says. With ``recovery.enabled`` a run of low-confidence frames turns the state to ``lost``:
the dynamic templates are frozen and the search widens until the target is found again. With
``size_calibration.enabled`` the reported boxes are scaled to the convention of the operator's box,
measured at ``initialize``; the search itself is unchanged. With ``classifier_fit.enabled`` a target
the network hardly sees gets the head's final classification layer refitted to its first frame
(``tracker.runtime.classifier_fit``), and that layer scores its every later search.

Every call validates its input before touching any state, so a rejected call (``ValueError``)
leaves the tracker exactly as it was; the whole per-frame state is one frozen record swapped in at
the end of a successful call.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tracker.model.decode import grid_centers, hanning_window
from tracker.runtime.backend import Feature, InferenceBackend, sigmoid
from tracker.runtime.classifier_fit import fit_classifier, grid_labels
from tracker.runtime.config import TrackerConfig
from tracker.runtime.crops import clip_box, crop_image, crop_window, map_back, normalize
from tracker.types import Box, TrackResult, TrackState

log = logging.getLogger(__name__)

BoxT = tuple[float, float, float, float]


# Search crops the size calibration boxes the target in: (centre shift in target widths / heights,
# scale of the box the crop is sized by), as tracking takes them after small position and size errors.
_CALIBRATION_CROPS = (
    (0.0, 0.0, 1.0),
    (0.2, 0.0, 1.0),
    (-0.2, 0.0, 1.0),
    (0.0, 0.2, 1.0),
    (0.0, -0.2, 1.0),
    (0.0, 0.0, 0.8),
    (0.0, 0.0, 1.25),
)
# The classifier fit's background-only crops: centre shifts in target widths / heights.
_AWAY_CROPS = ((-2.5, 0.0), (2.5, 0.0), (0.0, -2.5), (0.0, 2.5))
MIN_SCAN_SIDE_PX = 32.0  # the lost scan's smallest tile (TSIAMTPNTracker._scan_side)

Classifier = tuple[np.ndarray, float]  # a final classification layer: weights (C,), bias


@dataclass(frozen=True)
class _Slot:
    """One template: its crop (kept so a correction can restore it) and its cached feature."""

    crop: np.ndarray
    feat: Feature


@dataclass(frozen=True)
class _Stable:
    """The last stable frame's box and dynamic templates (Alg. 2's S_s)."""

    box: BoxT
    dynamic: tuple[_Slot, ...]


@dataclass(frozen=True)
class _State:
    box: BoxT  # current state: output box and next search centre
    static: _Slot
    dynamic: tuple[_Slot, ...]
    frame_index: int = 0
    health: TrackState = TrackState.TRACKING
    last_stable: _Stable | None = None
    corrections: int = 0
    low_frames: int = 0  # consecutive frames below the uncertain threshold
    anchor: BoxT | None = None  # last confident box: where a lost search is centred
    lost_frames: int = 0
    scan_cursor: int = 0
    # Width and height gains from the network's box convention (the state's) to the operator's:
    # reported boxes are the state's scaled by them, so the calibration never steers the search.
    size_gain: tuple[float, float] = (1.0, 1.0)
    selection_score: float | None = None  # median network score in the first-frame crops
    reported: BoxT | None = None  # the box last returned by track(), in the operator's convention
    classifier: Classifier | None = None  # the first-frame fit's layer; None: the network's own
    frame_shape: tuple[int, ...] = ()  # of the frame the target was selected in


@dataclass(frozen=True)
class _View:
    """One first-frame search crop: the box it was cut around, its side in image pixels and what
    the network found in it."""

    around: BoxT
    crop_size: int
    found: _Candidate


@dataclass(frozen=True)
class _Candidate:
    box: BoxT
    confidence: float
    hidden: np.ndarray | None = None  # the head's hidden features (N, C), when asked for


class TSiamTPNTracker:
    """``initialize(frame, box)`` once, then ``track(frame)`` per frame.

    With the ``siamtpn`` preset and a SiamTPN network (one template, xcorr, softmax) it behaves as
    the SiamTPN baseline: no smoothing, correction or update.

    ``trained_search_factor``: the search factor the network was trained with. A crop taken with
    another factor gets its predicted box extents scaled: at the preset's own factor by trained /
    used, the network sizing a box as if the crop had its training context (measured: the shipped
    model at 80/256 px, factor 4, scored 19.9 held-out TRE AUC unscaled, 34.1 scaled); at the
    recovery's wider factors by the square root of the factor ratio beyond that (trained / used
    there shrank a re-found box to 0.54 of the target's area at 7.5, 0.41 at 10; the square root
    fits the measured bias at 4 to 10 within 2 %: ``_extent_scale``). ``None``: never scaled.
    """

    def __init__(
        self,
        backend: InferenceBackend,
        config: TrackerConfig | None = None,
        trained_search_factor: float | None = None,
    ) -> None:
        self.backend = backend
        self.config = config or TrackerConfig()
        self.trained_search_factor = trained_search_factor
        n = backend.search_size // 16
        self._grid = np.asarray(grid_centers(n), dtype=np.float64)
        self._hann = np.asarray(hanning_window(n), dtype=np.float64)
        self._state: _State | None = None
        # initialize/track/reset read the state and swap in a new one: one call at a time, so a
        # re-selection from another thread is never overwritten by a track() already running
        self._calls = threading.Lock()

    # ----------------------------------------------------------------- public API
    @property
    def initialized(self) -> bool:
        return self._state is not None

    @property
    def state(self) -> TrackState | None:
        """Health after the last call; ``None`` before ``initialize``."""
        return None if self._state is None else self._state.health

    @property
    def box(self) -> Box | None:
        if self._state is None:
            return None
        return Box(*(self._state.reported or self._state.box))

    @property
    def selection_score(self) -> float | None:
        """How well the network sees the selected target in its own first frame: the median score
        over the size calibration's crops (``None`` without calibration or before ``initialize``).
        Near 0 the network hardly responds to the target, and tracking it is likely to fail."""
        return None if self._state is None else self._state.selection_score

    def reset(self) -> None:
        """Forget the target; ``track`` needs a new ``initialize``."""
        with self._calls:
            self._state = None

    def initialize(self, frame: np.ndarray, box: Box | Sequence[float]) -> None:
        """Start tracking ``box`` (x, y, w, h in pixels; must overlap the frame) in ``frame``."""
        with self._calls:
            self._initialize(frame, box)

    def _initialize(self, frame: np.ndarray, box: Box | Sequence[float]) -> None:
        _check_frame(frame)
        b = _check_box(box, frame.shape[1], frame.shape[0])
        static = self._template(frame, b)
        dynamic = tuple(static for _ in range(self.backend.num_templates - 1))
        feats = [static.feat] * self.backend.num_templates
        # The calibration's crops serve the classifier fit too: keep their hidden features when
        # a fit may follow, so those crops run through the network once.
        fit_possible = self.config.classifier_fit.enabled and self.backend.classifier() is not None
        views = (
            self._views(frame, b, feats, _CALIBRATION_CROPS, fit_possible)
            if self.config.size_calibration.enabled
            else []
        )
        gain, score = self._calibrate(frame, b, views)
        # The state starts at the given box, as without calibration: the search follows exactly the
        # same path, and only the reported boxes are scaled.
        self._state = _State(
            box=b,
            static=static,
            dynamic=dynamic,
            last_stable=_Stable(b, dynamic),
            # clipped, as every later anchor: a 1×1 px selection made the lost scan ~100k tiles
            anchor=clip_box(b, frame.shape[1], frame.shape[0], self.config.crops.clip_margin_px),
            size_gain=gain,
            selection_score=score,
            classifier=self._fit_classifier(frame, b, feats, score, views),
            frame_shape=frame.shape,
        )
        if score is not None and score < self.config.health.weak_selection_score:
            log.warning(
                "weak selection: the network scores the target %.2f in its own frame; tracking it is"
                " likely to fail%s (select a larger box around it, or another target)",
                score,
                ", even with its classifier refitted" if self._state.classifier is not None else "",
            )

    def track(self, frame: np.ndarray) -> TrackResult:
        """Track one frame; returns the box, the network's confidence in it and the health state.

        The frame must have the size of the one given to ``initialize`` (the boxes are in its pixels;
        a camera that changed resolution needs a new selection)."""
        with self._calls:
            return self._track(frame)

    def _track(self, frame: np.ndarray) -> TrackResult:
        if self._state is None:
            raise ValueError("track() called before initialize()")
        _check_frame(frame)
        if frame.shape != self._state.frame_shape:
            raise ValueError(
                f"frame is {frame.shape[1]}x{frame.shape[0]}, the target was selected in a "
                f"{self._state.frame_shape[1]}x{self._state.frame_shape[0]} one: initialize again"
            )
        st = dataclasses.replace(self._state, frame_index=self._state.frame_index + 1)
        if st.health is TrackState.LOST:
            st, conf = self._recover(frame, st)
        else:
            st, conf = self._step(frame, st)
        # in the frame whatever the state holds (the size gain may scale the box beyond it)
        h, w = frame.shape[:2]
        reported = clip_box(_scaled(st.box, st.size_gain), w, h, self.config.crops.clip_margin_px)
        self._state = st = dataclasses.replace(st, reported=reported)
        return TrackResult(box=Box(*reported), confidence=conf, state=st.health, frame_index=st.frame_index)

    # ----------------------------------------------------------------- per-frame logic
    def _step(self, frame: np.ndarray, st: _State) -> tuple[_State, float]:
        cfg = self.config
        feats = [st.static.feat, *(s.feat for s in st.dynamic)]
        cand = self._search(frame, st.box, cfg.crops.search_factor, feats, cfg.hanning_factor, st.classifier)
        prev = st.box
        box = cand.box
        if cfg.smoothing.enabled:
            box = _blend(box, prev, cfg.smoothing.alpha)
        dynamic, last_stable, corrections = st.dynamic, st.last_stable, st.corrections
        confidence = cand.confidence
        corrected = False
        c = cfg.correction
        if c.enabled and (c.max_corrections is None or corrections < c.max_corrections):
            if _jumped(box, prev, c.theta_d, c.theta_s):
                restore = last_stable or _Stable(prev, dynamic)
                log.debug("frame %d: box correction, back to %s", st.frame_index, restore.box)
                box, dynamic, corrections = restore.box, restore.dynamic, corrections + 1
                # the detection was rejected: the restored box is no measurement of this frame, so
                # no template is cut at it and its score (the rejected box's) is not reported
                corrected, confidence = True, 0.0
            else:
                last_stable = _Stable(box, dynamic)
        # The initial box may leave the frame; blending with it must not put the output outside.
        box = clip_box(box, frame.shape[1], frame.shape[0], cfg.crops.clip_margin_px)
        low = corrected or cand.confidence < cfg.health.uncertain_conf_th
        low_frames = st.low_frames + 1 if low else 0
        health = TrackState.UNCERTAIN if low else TrackState.TRACKING
        st = dataclasses.replace(
            st,
            box=box,
            dynamic=dynamic,
            last_stable=last_stable,
            corrections=corrections,
            low_frames=low_frames,
        )
        if health is TrackState.TRACKING:
            st = dataclasses.replace(st, anchor=box)
            if self._update_due(st.frame_index, cand.confidence):
                st = dataclasses.replace(st, dynamic=(*st.dynamic[1:], self._template(frame, box)))
        elif cfg.recovery.enabled and low_frames >= cfg.recovery.lost_after_frames:
            log.info("frame %d: target lost after %d uncertain frames", st.frame_index, low_frames)
            health = TrackState.LOST
            st = dataclasses.replace(st, box=st.anchor or box, lost_frames=0, scan_cursor=0)
        return dataclasses.replace(st, health=health), confidence

    def _views(
        self,
        frame: np.ndarray,
        box: BoxT,
        feats: list[Feature],
        geometry: Sequence[tuple[float, float, float]],
        keep_hidden: bool,
    ) -> list[_View]:
        """The network run on first-frame crops around ``box`` shifted by (dx, dy) target widths /
        heights and sized by ``s`` × the box, one per ``geometry`` row (dx, dy, s)."""
        x, y, w, h = box
        factor = self.config.crops.search_factor
        views = []
        for dx, dy, s in geometry:
            around = _scaled((x + dx * w, y + dy * h, w, h), (s, s))
            found = self._search(
                frame, around, factor, feats, self.config.hanning_factor, keep_hidden=keep_hidden
            )
            views.append(_View(around, crop_window(around, factor, self.backend.search_size).size, found))
        return views

    def _calibrate(
        self, frame: np.ndarray, box: BoxT, views: list[_View]
    ) -> tuple[tuple[float, float], float | None]:
        """Width and height gains that turn the network's boxes of the first frame into the given
        one: the median over the calibration's crops (``views``: around the target, shifted and
        rescaled as tracking would take them; one crop's answer is noisy), from those whose box
        centre lies in the target; and the median score of those crops (``None`` when calibration
        is off, ``views`` empty)."""
        cal = self.config.size_calibration
        if not views:
            return (1.0, 1.0), None
        x, y, w, h = box
        fh, fw = frame.shape[:2]
        given_inside = _inside_frame(box, fw, fh)
        # Log ratios per axis; an extent cut by the frame's edge (the given box's or the network's,
        # which is clipped) measures the edge, not the box convention, and is left out.
        ratios: tuple[list[float], list[float]] = ([], [])
        boxed, scores = 0, []
        for view in views:
            found = view.found.box
            scores.append(view.found.confidence)
            cx, cy = found[0] + found[2] / 2, found[1] + found[3] / 2
            if not (x <= cx <= x + w and y <= cy <= y + h):
                continue
            boxed += 1
            for axis, (given, net) in enumerate(((w, found[2]), (h, found[3]))):
                if given_inside[axis] and _inside_frame(found, fw, fh)[axis]:
                    ratios[axis].append(math.log(given / net))
        score = float(np.median(scores))
        if boxed * 2 <= len(views):
            log.info(
                "size calibration skipped: the network boxed the target in %d of %d crops",
                boxed,
                len(views),
            )
            return (1.0, 1.0), score
        limit = math.log(cal.max_gain)
        gw, gh = (
            math.exp(float(np.clip(np.median(r) * cal.strength, -limit, limit)))
            if len(r) * 2 > len(views)
            else 1.0
            for r in ratios
        )
        log.debug("size calibration: width ×%.2f, height ×%.2f from %d crops", gw, gh, boxed)
        return (gw, gh), score

    def _fit_classifier(
        self,
        frame: np.ndarray,
        box: BoxT,
        feats: list[Feature],
        selection_score: float | None,
        calibration_views: list[_View],
    ) -> Classifier | None:
        """The final classification layer refitted to this target (``classifier_fit``), or
        ``None`` to keep the network's own: fit off, a target the network already sees (selection
        score at or above ``max_selection_score``), or a backend without hidden features. Its
        crops are the calibration's (``calibration_views``, with hidden features; run here when
        calibration is off) and ``away_crops`` more."""
        fit = self.config.classifier_fit
        if not fit.enabled:
            return None
        if fit.max_selection_score is not None and (
            selection_score is None or selection_score >= fit.max_selection_score
        ):
            return None
        initial = self.backend.classifier()
        if initial is None:
            log.info("classifier fit skipped: backend %s exposes no classifier features", self.backend.name)
            return None
        views = calibration_views or self._views(frame, box, feats, _CALIBRATION_CROPS, True)
        away = [(dx, dy, 1.0) for dx, dy in _AWAY_CROPS[: fit.away_crops]]
        views = [*views, *self._views(frame, box, feats, away, True)]
        x, y, w, h = box
        n = self.backend.search_size // 16
        rows, labels = [], []
        for view in views:
            hidden = view.found.hidden
            if hidden is None or not np.isfinite(hidden).all():
                log.warning(
                    "classifier fit skipped: backend %s returned non-finite output", self.backend.name
                )
                return None
            # The crop's top-left corner in the image, as map_back places it.
            size = view.crop_size
            ox = view.around[0] + view.around[2] / 2 - size / 2
            oy = view.around[1] + view.around[3] / 2 - size / 2
            x1, y1, x2, y2 = (v / size for v in (x - ox, y - oy, x + w - ox, y + h - oy))
            rows.append(hidden)
            labels.append(grid_labels((x1, y1, x2, y2), n))
        weights, bias = fit_classifier(
            np.concatenate(rows), np.concatenate(labels), initial, fit.steps, fit.learning_rate, fit.l2
        )
        log.info(
            "classifier fitted to the target (selection score %s): %d crops",
            "n/a" if selection_score is None else f"{selection_score:.3f}",
            len(views),
        )
        return weights, bias

    def _update_due(self, frame_index: int, conf: float) -> bool:
        u = self.config.update
        return (
            u.enabled
            and self.backend.num_templates > 1
            and frame_index % u.interval_frames == 0
            and conf > u.conf_th
        )

    def _extent_scale(self, factor: float) -> float:
        """What the network's box extents are multiplied by in a crop of ``factor``. Its boxes grow
        with the square root of the target's size in the crop, not in proportion: the median box
        area over the true one on the held-out training sequences (80/256 px, unscaled) was 0.62,
        0.80, 0.92, 1.21, 1.56 at factors 4, 5, 6, 7.5, 10, i.e. sides of sqrt(factor / 6.4), which
        sqrt(6.4 / factor) undoes (trained / own at the preset's own factor 4 is sqrt(6.25 / 4))."""
        if self.trained_search_factor is None:
            return 1.0
        own = self.config.crops.search_factor
        return (self.trained_search_factor / own) * math.sqrt(own / factor)

    def _recover(self, frame: np.ndarray, st: _State) -> tuple[_State, float]:
        """One frame of the lost-target search: wider crops first, then a tiled whole-frame scan."""
        rec = self.config.recovery
        anchor = st.anchor or st.box
        lost_frames = st.lost_frames + 1
        stage = (lost_frames - 1) // rec.frames_per_widen
        cursor = st.scan_cursor
        if stage < len(rec.widen_factors):
            feats = [st.static.feat, *(s.feat for s in st.dynamic)]
            best = self._search(
                frame, anchor, rec.widen_factors[stage], feats, self.config.hanning_factor, st.classifier
            )
        else:
            static_only = [st.static.feat] * self.backend.num_templates
            tiles = self._scan_tiles(frame, anchor)
            # each tile searched with a crop of the tile's side, so the tiles cover the frame
            window = crop_window(anchor, self.config.crops.search_factor, self.backend.search_size).size
            factor = self.config.crops.search_factor * self._scan_side(anchor) / max(float(window), 1.0)
            best = _Candidate(anchor, 0.0)
            for k in range(min(rec.scan_tiles_per_frame, len(tiles))):
                centre = tiles[(cursor + k) % len(tiles)]
                tile_box = (centre[0] - anchor[2] / 2, centre[1] - anchor[3] / 2, anchor[2], anchor[3])
                # Position in a tile says nothing about the target, so no window prior here.
                cand = self._search(frame, tile_box, factor, static_only, 0.0, st.classifier)
                if cand.confidence > best.confidence:
                    best = cand
            cursor = (cursor + rec.scan_tiles_per_frame) % len(tiles)
        if best.confidence > rec.reacquire_conf_th:
            log.info("frame %d: target re-acquired (conf %.3f)", st.frame_index, best.confidence)
            st = dataclasses.replace(
                st,
                box=best.box,
                anchor=best.box,
                health=TrackState.TRACKING,
                low_frames=0,
                lost_frames=0,
                last_stable=_Stable(best.box, st.dynamic),
            )
            return st, best.confidence
        st = dataclasses.replace(st, box=anchor, lost_frames=lost_frames, scan_cursor=cursor)
        return st, best.confidence

    def _scan_side(self, anchor: BoxT) -> float:
        """A scan tile's side: the anchor's search window, at least :data:`MIN_SCAN_SIDE_PX` (a 1 px
        anchor, with ``clip_margin_px`` 0, made ~100k tiles of a 1280×720 frame)."""
        window = crop_window(anchor, self.config.crops.search_factor, self.backend.search_size).size
        return max(float(window), MIN_SCAN_SIDE_PX)

    def _scan_tiles(self, frame: np.ndarray, anchor: BoxT) -> list[tuple[float, float]]:
        """Search-sized tile centres covering the frame, nearest to the anchor first."""
        h, w = frame.shape[:2]
        side = self._scan_side(anchor)
        stride = max(1.0, side * (1.0 - self.config.recovery.scan_overlap))

        def centres(extent: int) -> list[float]:
            if side >= extent:
                return [extent / 2.0]
            count = math.ceil((extent - side) / stride) + 1
            return list(np.linspace(side / 2.0, extent - side / 2.0, count))

        ax, ay = anchor[0] + anchor[2] / 2, anchor[1] + anchor[3] / 2
        tiles = [(x, y) for y in centres(h) for x in centres(w)]
        return sorted(tiles, key=lambda c: (c[0] - ax) ** 2 + (c[1] - ay) ** 2)

    # ----------------------------------------------------------------- network plumbing
    def _template(self, frame: np.ndarray, box: BoxT) -> _Slot:
        crop, _ = crop_image(frame, box, self.config.crops.template_factor, self.backend.template_size)
        return _Slot(crop=crop, feat=self.backend.encode_template(normalize(crop)))

    def _search(
        self,
        frame: np.ndarray,
        around: BoxT,
        factor: float,
        feats: list[Feature],
        hanning: float,
        classifier: Classifier | None = None,
        keep_hidden: bool = False,
    ) -> _Candidate:
        """Run the network on the crop around ``around``; the best box in image pixels, clipped.
        With ``classifier`` the scores are that layer's over the network's hidden features; with
        ``keep_hidden`` the candidate carries those features."""
        crop, win = crop_image(frame, around, factor, self.backend.search_size)
        hidden = None
        if classifier is None and not keep_hidden:
            score, ltrb = self.backend.track(normalize(crop), feats)
        else:
            score, ltrb, hidden = self.backend.track_features(normalize(crop), feats)
            if classifier is not None:
                score = sigmoid(np.asarray(hidden, dtype=np.float64) @ classifier[0] + classifier[1])
        score = np.asarray(score, dtype=np.float64)
        ltrb = np.asarray(ltrb, dtype=np.float64)
        ltrb = ltrb * self._extent_scale(factor)
        if score.shape != self._hann.shape or ltrb.shape != (*self._hann.shape, 4):
            raise RuntimeError(f"backend {self.backend.name} returned score {score.shape}, ltrb {ltrb.shape}")
        if not (np.isfinite(score).all() and np.isfinite(ltrb).all()):
            # Never let a non-finite network output become a box; treat the frame as a miss.
            log.warning("backend %s returned non-finite output; frame treated as a miss", self.backend.name)
            return _Candidate(around, 0.0)
        p = np.clip(score, 0.0, 1.0)
        ranked = (1.0 - hanning) * p
        if self.config.shape_penalty > 0:
            ref = (around[2] / win.size, around[3] / win.size)
            ranked = ranked * shape_change_penalty(ltrb, ref, self.config.shape_penalty)
        ranked = ranked + hanning * self._hann
        k = int(np.argmax(ranked))
        g = self._grid[k]
        xyxy = np.concatenate([g - ltrb[k, :2], g + ltrb[k, 2:]])
        centre = (around[0] + around[2] / 2, around[1] + around[3] / 2)
        box = map_back(xyxy, win, centre)
        h, w = frame.shape[:2]
        # The window chooses among candidates but is no evidence the target is there: the
        # confidence is the network's own score, so health and updates mean the same at any
        # window weight (with a strong window the blend alone would keep a lost target "tracking").
        return _Candidate(
            clip_box(box, w, h, self.config.crops.clip_margin_px),
            float(p[k]),
            hidden if keep_hidden else None,
        )


def shape_change_penalty(ltrb: np.ndarray, ref_wh: tuple[float, float], k: float) -> np.ndarray:
    """``exp(−k·(size change · aspect change − 1))`` per grid point, each change ≥ 1 (SiamRPN's
    scale penalty): a box that keeps the reference's size and aspect gets 1, a look-alike of another
    shape less. ``ltrb`` (N, 4) and ``ref_wh`` in the same (crop) units."""
    w = np.maximum(ltrb[:, 0] + ltrb[:, 2], 1e-6)
    h = np.maximum(ltrb[:, 1] + ltrb[:, 3], 1e-6)
    rw, rh = max(ref_wh[0], 1e-6), max(ref_wh[1], 1e-6)
    size = np.sqrt(w * h) / math.sqrt(rw * rh)
    aspect = (w / h) / (rw / rh)
    change = np.maximum(size, 1.0 / size) * np.maximum(aspect, 1.0 / aspect)
    return np.exp(-k * (change - 1.0))


def _scaled(box: BoxT, gain: tuple[float, float]) -> BoxT:
    """``box`` with its width and height multiplied by ``gain``, about the same centre."""
    x, y, w, h = box
    gw, gh = w * gain[0], h * gain[1]
    return (x + (w - gw) / 2, y + (h - gh) / 2, gw, gh)


def _inside_frame(box: BoxT, width: int, height: int) -> tuple[bool, bool]:
    """Whether ``box``'s horizontal and vertical extents lie inside the frame, uncut by its edges."""
    x, y, w, h = box
    return (x > 0.0 and x + w < width, y > 0.0 and y + h < height)


def _blend(new: BoxT, prev: BoxT, alpha: float) -> BoxT:
    """Alg. 1: α·new + (1−α)·prev on (x, y, w, h)."""
    x, y, w, h = (alpha * n + (1.0 - alpha) * p for n, p in zip(new, prev))
    return (x, y, w, h)


def _jumped(box: BoxT, prev: BoxT, theta_d: float, theta_s: float) -> bool:
    """Alg. 2's test: centre moved more than θ_d × previous diagonal, or area grew more than θ_s."""
    d = math.hypot(box[0] + box[2] / 2 - prev[0] - prev[2] / 2, box[1] + box[3] / 2 - prev[1] - prev[3] / 2)
    r = (box[2] * box[3]) / (prev[2] * prev[3])
    return d > theta_d * math.hypot(prev[2], prev[3]) or r > theta_s


def _check_frame(frame: object) -> None:
    if not isinstance(frame, np.ndarray):
        raise ValueError(f"frame must be a numpy array, got {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise ValueError(f"frame must be uint8 RGB, got dtype {frame.dtype}")
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"frame must be H×W×3 (RGB), got shape {frame.shape}")
    if frame.shape[0] == 0 or frame.shape[1] == 0:
        raise ValueError(f"frame is empty: shape {frame.shape}")


def _check_box(box: Box | Sequence[float], width: int, height: int) -> BoxT:
    if isinstance(box, str | bytes | bytearray):  # tuple("1234") would be a box
        raise ValueError(f"box must be (x, y, w, h) numbers, got {box!r}")
    values = box.as_tuple() if isinstance(box, Box) else tuple(box)
    if any(isinstance(v, bool | str | bytes) for v in values):
        raise ValueError(f"box values must be numbers, got {values!r}")
    if len(values) != 4:
        raise ValueError(f"box must be (x, y, w, h), got {values!r}")
    try:
        x, y, w, h = (float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"box values must be numbers, got {values!r}") from None
    if not all(math.isfinite(v) for v in (x, y, w, h)):
        raise ValueError(f"box must be finite, got {values!r}")
    if w <= 0 or h <= 0:
        raise ValueError(f"box must have positive size, got w={w}, h={h}")
    if x >= width or y >= height or x + w <= 0 or y + h <= 0:
        raise ValueError(f"box {values!r} lies outside the {width}×{height} frame")
    return (x, y, w, h)
