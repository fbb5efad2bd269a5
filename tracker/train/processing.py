"""Crops and augmentation of one training sample (spec §9.4)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from tracker.runtime.crops import IMAGENET_MEAN, IMAGENET_STD, box_to_crop, sample_crop
from tracker.train.sequences import box_is_usable

Box = tuple[float, float, float, float]


class InvalidSampleError(ValueError):
    """The draw cannot make a valid sample (the caller redraws)."""


@dataclass(frozen=True)
class CropSpec:
    """Crop sizes, context factors and augmentation strengths."""

    template_size: int = 80
    search_size: int = 320
    template_factor: float = 1.5
    search_factor: float = 5.0
    scale_jitter: float = 0.25
    center_jitter: float = 4.5
    gray_prob: float = 0.05
    frame_flip_prob: float = 0.5
    crop_flip_prob: float = 0.5
    brightness_jitter: float = 0.2  # factor drawn in U(1 − j, 1 + j)
    feature_stride: int = 16


@dataclass(frozen=True, eq=False)
class Sample:
    """One processed sample: normalised crops and the search GT in normalised crop coordinates.

    ``templates`` (T, 3, St, St) float32, ``search`` (Ns, 3, Ss, Ss) float32, ``search_box``
    (Ns, 4) float32 x, y, w, h in [0, 1] units of the search crop.
    """

    templates: np.ndarray
    search: np.ndarray
    search_box: np.ndarray


def jitter_box(rng: np.random.Generator, box: Box, scale_jitter: float, center_jitter: float) -> Box:
    """Scale jitter ``wh·exp(N(0,1)·s)`` per side, then centre jitter ``sqrt(w'h')·c·(U − 0.5)``."""
    x, y, w, h = box
    w2, h2 = (float(v) for v in np.array([w, h]) * np.exp(rng.standard_normal(2) * scale_jitter))
    max_offset = math.sqrt(w2 * h2) * center_jitter
    cx, cy = (float(v) for v in np.array([x + 0.5 * w, y + 0.5 * h]) + max_offset * (rng.random(2) - 0.5))
    return (cx - 0.5 * w2, cy - 0.5 * h2, w2, h2)


def _to_gray_bgr(image: np.ndarray) -> np.ndarray:
    """BGR crop → gray replicated to 3 channels."""
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return np.repeat(gray[:, :, None], 3, axis=2)


def _mostly_padding(mask: np.ndarray, stride: int) -> bool:
    """True when the crop is all padding, or all padding at feature resolution (S // stride)."""
    if mask.all():
        return True
    n = max(mask.shape[0] // stride, 1)
    small = cv2.resize(mask.astype(np.uint8), (n, n), interpolation=cv2.INTER_NEAREST)
    return bool(small.all())


def _crop(
    image: np.ndarray, crop_box: Box, gt_box: Box, factor: float, size: int, stride: int
) -> tuple[np.ndarray, np.ndarray]:
    try:
        crop, win, mask = sample_crop(image, crop_box, factor, size)
    except ValueError as exc:
        raise InvalidSampleError(str(exc)) from exc
    if _mostly_padding(mask, stride):
        raise InvalidSampleError("crop is all padding")
    return crop, box_to_crop(gt_box, win)


def _finish(
    rng: np.random.Generator,
    crop: np.ndarray,
    box_norm: np.ndarray,
    spec: CropSpec,
    bright: bool,
    flip_all: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-crop roll: brightness, independent flip (XOR the sample's joint flip), normalisation."""
    x = crop.astype(np.float32) * (1.0 / 255.0)
    if bright and spec.brightness_jitter > 0:
        factor = rng.uniform(1.0 - spec.brightness_jitter, 1.0 + spec.brightness_jitter)
        x = np.clip(x * np.float32(factor), 0.0, 1.0)
    box = box_norm.copy()
    if (rng.random() < spec.crop_flip_prob) != flip_all:
        x = x[:, ::-1]
        box[0] = 1.0 - box[0] - box[2]
    return _normalize_unit(x), box


def _normalize_unit(x: np.ndarray) -> np.ndarray:
    """Float RGB in [0, 1] (H×W×3) → ImageNet-normalised 3×H×W float32 (as ``crops.normalize``)."""
    y = (x - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(y.transpose(2, 0, 1), dtype=np.float32)


SearchEdit = Callable[[np.ndarray, np.ndarray], np.ndarray]


def paste_patch(
    rng: np.random.Generator,
    crop: np.ndarray,
    target: np.ndarray,
    patch: np.ndarray,
    size_jitter: float = 0.3,
) -> np.ndarray:
    """``crop`` (S×S×3 uint8) with ``patch`` (h×w×3, another object's pixels) pasted where it does
    not touch the target box ``target`` (x, y, w, h in crop units); unchanged when no place fits.

    The patch keeps its aspect and takes the target's area times ``exp(N(0, 1)·size_jitter)``; its
    edges are feathered over an eighth of its shorter side so that a seam does not mark it."""
    s = crop.shape[0]
    tx, ty, tw, th = (float(v) * s for v in target[:4])
    area = max(tw * th, 16.0) * math.exp(rng.standard_normal() * size_jitter)
    aspect = patch.shape[1] / patch.shape[0]
    pw = round(min(max(math.sqrt(area * aspect), 4.0), s / 2))
    ph = round(min(max(math.sqrt(area / aspect), 4.0), s / 2))
    for _ in range(20):
        x0, y0 = int(rng.integers(0, s - pw + 1)), int(rng.integers(0, s - ph + 1))
        apart = x0 >= tx + tw or x0 + pw <= tx or y0 >= ty + th or y0 + ph <= ty
        if apart:
            break
    else:
        return crop
    resized = cv2.resize(patch, (pw, ph), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    ramp = max(min(pw, ph) // 8, 1)
    ax = np.clip((np.minimum(np.arange(pw), np.arange(pw)[::-1]) + 1) / ramp, 0.0, 1.0)
    ay = np.clip((np.minimum(np.arange(ph), np.arange(ph)[::-1]) + 1) / ramp, 0.0, 1.0)
    alpha = (ay[:, None] * ax[None, :])[:, :, None].astype(np.float32)
    out = crop.copy()
    region = out[y0 : y0 + ph, x0 : x0 + pw].astype(np.float32)
    out[y0 : y0 + ph, x0 : x0 + pw] = np.clip(alpha * resized + (1.0 - alpha) * region + 0.5, 0, 255).astype(
        np.uint8
    )
    return out


def _crop_boxes(
    boxes: Callable[[int], Box],
    ids: list[int],
    own_box_ids: set[int],
    dynamic_box: Callable[[int], Box] | None,
) -> dict[int, Box]:
    """The box each frame of ``ids`` is cropped at: its own, or for a frame only dynamic templates
    use (not in ``own_box_ids``) ``dynamic_box``'s; ``InvalidSampleError`` where none is usable."""
    out = {}
    for i in ids:
        b = boxes(i)
        if not box_is_usable(b) and dynamic_box is not None and i not in own_box_ids:
            b = dynamic_box(i)
        if not box_is_usable(b):
            raise InvalidSampleError(f"frame {i} has no usable box {b}")
        out[i] = b
    return out


def make_sample(
    rng: np.random.Generator,
    load: Callable[[int], np.ndarray],
    boxes: Callable[[int], Box],
    template_ids: tuple[int, ...],
    search_ids: tuple[int, ...],
    spec: CropSpec,
    brightness: bool = True,
    search_edit: SearchEdit | None = None,
    dynamic_box: Callable[[int], Box] | None = None,
) -> Sample:
    """Crop and augment one sample; raises ``InvalidSampleError`` (or an I/O error) for a redraw.

    ``load(i)`` gives frame ``i`` as BGR uint8 (OpenCV's order), ``boxes(i)`` its GT box. Templates
    are GT-centred crops (no jitter); the search crop is taken around a jittered box.
    ``dynamic_box(i)``, when given, is the box a dynamic template (slot ≥ 1; spec §9.3: its frame
    may be invisible) on a frame ``i`` without a usable box of its own is cropped at, e.g. that of
    the nearest visible frame. The static template (slot 0) and the searches need their own box.
    ``search_edit(crop, box)``, when given, may change each search crop (BGR, before colour, flips
    and normalisation; ``box`` its target in crop units), e.g. paste a distractor. Given a
    generator of its own, it leaves the sample's other draws the same as without it.

    Colour conversion, grayscale and the joint flip act on the crops, not the full frames: cropping
    commutes with them (up to sub-pixel rounding of the window), and the crops are far smaller.
    """
    ids = sorted(set(template_ids) | set(search_ids))
    frames = {i: load(i) for i in ids}
    gts = _crop_boxes(boxes, ids, {*template_ids[:1], *search_ids}, dynamic_box)
    gray = rng.random() < spec.gray_prob
    flip_all = rng.random() < spec.frame_flip_prob

    def colour(crop: np.ndarray) -> np.ndarray:
        return _to_gray_bgr(crop) if gray else cv2.cvtColor(crop, cv2.COLOR_BGR2RGB)

    templates = []
    for i in template_ids:
        crop, box_n = _crop(
            frames[i], gts[i], gts[i], spec.template_factor, spec.template_size, spec.feature_stride
        )
        templates.append(_finish(rng, colour(crop), box_n, spec, brightness, flip_all)[0])
    searches, search_boxes = [], []
    for i in search_ids:
        crop_box = jitter_box(rng, gts[i], spec.scale_jitter, spec.center_jitter)
        crop, box_n = _crop(
            frames[i], crop_box, gts[i], spec.search_factor, spec.search_size, spec.feature_stride
        )
        if search_edit is not None:
            crop = search_edit(crop, box_n)
        img, box_n = _finish(rng, colour(crop), box_n, spec, brightness, flip_all)
        searches.append(img)
        search_boxes.append(box_n)
    return Sample(
        templates=np.stack(templates),
        search=np.stack(searches),
        search_box=np.asarray(search_boxes, dtype=np.float32),
    )


EMPTY_BOX = np.zeros(4, dtype=np.float32)


def permute_channels(crops: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Normalised crops (..., 3, H, W) with their RGB channels in ``order``: undone normalisation,
    permuted, normalised again (the ImageNet mean and std differ per channel)."""
    mean = IMAGENET_MEAN[:, None, None]
    std = IMAGENET_STD[:, None, None]
    rgb = crops * std + mean
    return ((rgb[..., order, :, :] - mean) / std).astype(np.float32)


def random_crop_box(
    rng: np.random.Generator, image_shape: tuple[int, ...], like: Box, scale_jitter: float
) -> Box:
    """A box of ``like``'s jittered size centred uniformly in the image."""
    h, w = image_shape[:2]
    _, _, bw, bh = jitter_box(rng, like, scale_jitter, 0.0)
    cx, cy = rng.uniform(0, w), rng.uniform(0, h)
    return (cx - 0.5 * bw, cy - 0.5 * bh, bw, bh)


def make_search_at(
    rng: np.random.Generator,
    image: np.ndarray,
    crop_box: Box,
    target_box: Box | None,
    spec: CropSpec,
    brightness: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """A search crop around any ``crop_box`` of ``image`` → (3×S×S, target box in the crop).

    The label is the target's box when its centre lies in the crop; otherwise, or with no
    ``target_box`` (``image`` is another sequence's frame), it is the empty box (0, 0, 0, 0), which
    has no grid point inside it: the cls label is all background and the box losses skip it.
    """
    crop, win, mask = sample_crop(image, crop_box, spec.search_factor, spec.search_size)
    if _mostly_padding(mask, spec.feature_stride):
        raise InvalidSampleError("crop is all padding")
    box = EMPTY_BOX
    if target_box is not None:
        inside = box_to_crop(target_box, win).astype(np.float32)
        cx, cy = inside[0] + 0.5 * inside[2], inside[1] + 0.5 * inside[3]
        if 0.0 < cx < 1.0 and 0.0 < cy < 1.0:
            box = inside
    gray = rng.random() < spec.gray_prob
    img = _to_gray_bgr(crop) if gray else cv2.cvtColor(crop, cv2.COLOR_BGR2RGB)
    x_n, box = _finish(rng, img, box, spec, brightness, False)
    return x_n, box if box[2] > 0 else EMPTY_BOX.copy()
