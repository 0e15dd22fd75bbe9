"""One random augmentation applied alike to both frames of a training pair, boxes transformed in sync.

Geometry (one affine map per pair, or per tile of a 4-tile mosaic): a scale chosen so that the median person of
frame t is ``median_height_range`` pixels tall (log-uniform; small people matter), a random crop of the output
size (centred near a random person most of the time), and a horizontal flip. Photometry (the same draw for both
frames): colour jitter (brightness, contrast, saturation, hue), Gaussian blur, JPEG re-encoding at a random
quality. Copy-paste (``paste_prob``): people of the assembled pair are copied, shrunk to ``paste_height_range``
pixels, and pasted elsewhere into both frames alike (the t-1 copy keeps the person's motion, scaled), with a
feathered elliptical mask, so that small people are seen more often than the data holds them. Outputs are RGB
float ``[3, H, W]`` tensors in [0, 1] with the letterbox padding exactly 0.5, and boxes ``x1, y1, x2, y2`` in
network-input pixels.

With ``AugmentSettings.train = False`` the map is the deterministic letterbox (fit, centred, no flip, no photometry),
as at inference.

Frame t's people cut by the crop to less than ``min_visible_fraction`` of their area become ignore regions; the
previous frame's people (the tracklets to be) are kept when at least ``min_box_size`` pixels remain.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from gsdt_core.training.datasets import FrameRecord, LoadedFrame, load_frame
from gsdt_core.training.image_cache import ImageCache

PAD_VALUE = 0.5
_PAD_U8 = 128


@dataclass(frozen=True)
class AugmentSettings:
    """Augmentation of training pairs (all probabilities per pair).

    Attributes:
        output_size: ``(W, H)`` of the network input, multiples of 32.
        train: False = deterministic letterbox only (validation).
        median_height_range: pixels; frame t is scaled so its median person height is log-uniform in this range.
        no_people_scale_range: frames without people: factor on the letterbox-fit scale.
        scale_limits: the scale never leaves this range (guards against tiny or huge boxes in the data).
        person_crop_prob: probability that the crop is placed to contain a random person's centre.
        flip_prob: horizontal flip.
        aspect_range: the horizontal scale is the vertical one times a factor drawn log-uniformly in this range
            (people drawn wider or narrower, as cameras that look down on them or lenses that stretch them show
            them); heights keep ``median_height_range``. ``(1, 1)``: the aspect ratio as recorded.
        colour_prob, brightness, contrast, saturation, hue: colour jitter; factors drawn in ``1 +- value``, hue
            shift in ``+- hue`` of a full turn.
        blur_prob, blur_sigma: Gaussian blur with sigma drawn in the range (output pixels).
        jpeg_prob, jpeg_quality: JPEG re-encoding at a quality drawn in the range.
        mosaic_prob: a 4-tile mosaic of four pairs (split point drawn in 30..70% of each side).
        paste_prob: probability of copy-paste on a pair (training only).
        paste_count: how many copies per pair, drawn uniformly in ``[low, high]``.
        paste_height_range: pixels; a copy's height is log-uniform in this range (never larger than its source).
        paste_min_source_height: pixels; only people at least this tall (and whole inside both frames) are copied.
        min_visible_fraction: frame-t people keeping less of their area inside the crop become ignore regions.
        min_box_size: pixels; boxes thinner than this inside the crop are dropped (frame t: made ignore regions).
    """

    output_size: tuple[int, int] = (384, 384)
    train: bool = True
    median_height_range: tuple[float, float] = (40.0, 150.0)
    no_people_scale_range: tuple[float, float] = (0.5, 1.5)
    scale_limits: tuple[float, float] = (0.05, 4.0)
    person_crop_prob: float = 0.8
    flip_prob: float = 0.5
    aspect_range: tuple[float, float] = (1.0, 1.0)
    colour_prob: float = 0.8
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.4
    hue: float = 0.03
    blur_prob: float = 0.2
    blur_sigma: tuple[float, float] = (0.3, 1.2)
    jpeg_prob: float = 0.3
    jpeg_quality: tuple[int, int] = (40, 95)
    mosaic_prob: float = 0.0
    paste_prob: float = 0.0
    paste_count: tuple[int, int] = (1, 4)
    paste_height_range: tuple[float, float] = (16.0, 64.0)
    paste_min_source_height: float = 24.0
    min_visible_fraction: float = 0.3
    min_box_size: float = 2.0

    def __post_init__(self) -> None:
        w, h = self.output_size
        if w <= 0 or h <= 0 or w % 32 or h % 32:
            raise ValueError(f"output_size must be positive multiples of 32, got {w}x{h}")
        lo, hi = self.median_height_range
        if not 0 < lo <= hi:
            raise ValueError(f"median_height_range must satisfy 0 < low <= high, got {self.median_height_range}")
        if not 0 < self.aspect_range[0] <= self.aspect_range[1]:
            raise ValueError(f"aspect_range must satisfy 0 < low <= high, got {self.aspect_range}")
        if not 0 <= self.paste_count[0] <= self.paste_count[1]:
            raise ValueError(f"paste_count must satisfy 0 <= low <= high, got {self.paste_count}")
        if not 0 < self.paste_height_range[0] <= self.paste_height_range[1]:
            raise ValueError(f"paste_height_range must satisfy 0 < low <= high, got {self.paste_height_range}")
        for name in ("person_crop_prob", "flip_prob", "colour_prob", "blur_prob", "jpeg_prob", "mosaic_prob",
                     "paste_prob"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {p}")


@dataclass(frozen=True)
class AffinePlan:
    """The geometric map of one pair: ``x_out = scale * aspect * x + tx`` (then ``x_out -> W_out - x_out`` if
    flipped), ``y_out = scale * y + ty``, from full-resolution image pixels to an output of ``out_size = (W, H)``."""

    scale: float
    tx: float
    ty: float
    flip: bool
    out_size: tuple[int, int]
    aspect: float = 1.0

    @property
    def min_scale(self) -> float:
        """The smaller of the two axes' scales (what the decode may reduce to)."""
        return self.scale * min(self.aspect, 1.0)

    def matrix(self, pixel_scale: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
        """``[2, 3] float64`` for an image whose pixels are ``pixel_scale = (qx, qy)`` times the full-res ones."""
        qx, qy = pixel_scale
        sx, sy = self.scale * self.aspect / qx, self.scale / qy
        if self.flip:
            return np.array([[-sx, 0.0, self.out_size[0] - self.tx], [0.0, sy, self.ty]])
        return np.array([[sx, 0.0, self.tx], [0.0, sy, self.ty]])

    def apply_boxes(self, boxes: np.ndarray) -> np.ndarray:
        """``[N, 4]`` full-res x1, y1, x2, y2 -> ``[N, 4]`` output x1, y1, x2, y2 (not clipped)."""
        return transform_boxes(boxes, self.matrix())


@dataclass(frozen=True, eq=False)
class AugmentedPair:
    """A pair ready for the network.

    Attributes:
        prev_image, image: ``[3, H, W] float32`` RGB in [0, 1], padding 0.5 (frames t-1 and t).
        prev_boxes: ``[T, 4] float32`` x1, y1, x2, y2 input pixels: frame t-1's people (clipped).
        prev_ids: ``[T] int64`` their identities (-1 unknown).
        boxes: ``[N, 4] float32`` frame t's people (clipped).
        ids: ``[N] int64``.
        ignore: ``[M, 4] float32`` frame t's ignore regions (clipped).
    """

    prev_image: Tensor
    image: Tensor
    prev_boxes: np.ndarray
    prev_ids: np.ndarray
    boxes: np.ndarray
    ids: np.ndarray
    ignore: np.ndarray


@dataclass(frozen=True)
class PairSource:
    """Two frame records of one sequence (t-1 may equal t for stills) and their dataset's identity offset."""

    prev: FrameRecord
    cur: FrameRecord
    id_offset: int = 0


def transform_boxes(boxes: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``[N, 4]`` x1, y1, x2, y2 through an axis-aligned affine ``m [2, 3]`` (scale, flip, shift) ->
    ``[N, 4] float32`` x1, y1, x2, y2 (corners re-sorted after a flip)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    xs = boxes[:, [0, 2]] * m[0, 0] + m[0, 2]
    ys = boxes[:, [1, 3]] * m[1, 1] + m[1, 2]
    return np.stack([xs.min(1), ys.min(1), xs.max(1), ys.max(1)], axis=1).astype(np.float32)


def _pixel_centre_matrix(m: np.ndarray) -> np.ndarray:
    """The affine ``m [2, 3]`` of box coordinates (pixel ``u`` spans ``[u, u + 1)``) rewritten for OpenCV's
    warp, whose integer coordinates are pixel centres: ``dst + 0.5 = m (src + 0.5)``."""
    out = m.copy()
    out[:, 2] = m[:, :2] @ np.array([0.5, 0.5]) + m[:, 2] - 0.5
    return out


def _clip(boxes: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    out = boxes.copy()
    out[:, [0, 2]] = out[:, [0, 2]].clip(0, w)
    out[:, [1, 3]] = out[:, [1, 3]].clip(0, h)
    return out


def _areas(boxes: np.ndarray) -> np.ndarray:
    return np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)


def _to_tensor(bgr: np.ndarray, valid: np.ndarray) -> Tensor:
    """``[H, W, 3] uint8`` BGR + ``[H, W] bool`` valid -> ``[3, H, W] float32`` RGB in [0, 1], invalid = 0.5."""
    rgb = torch.from_numpy(np.ascontiguousarray(bgr[:, :, ::-1].transpose(2, 0, 1))).float().div_(255.0)
    rgb[:, ~torch.from_numpy(valid)] = PAD_VALUE
    return rgb


class PairAugmenter:
    """Loads and augments pairs; ``__call__`` takes 1 pair (or 4 for a mosaic) and returns an ``AugmentedPair``.

    Args:
        settings: the augmentation.
        cache_mb: decoded images kept in memory per process (LRU; 0 = decode every time). The development data
            (TUD-Stadtmitte + MOT17-mini) fits in about 0.5 GB.
    """

    def __init__(self, settings: AugmentSettings = AugmentSettings(), cache_mb: int = 1024) -> None:
        self.settings = settings
        self.cache = ImageCache(int(cache_mb) * 2**20)

    def wants_mosaic(self, rng: np.random.Generator) -> bool:
        """Draw whether the next sample is a mosaic (never outside training)."""
        return self.settings.train and self.settings.mosaic_prob > 0 and rng.random() < self.settings.mosaic_prob

    # ---------------------------------------------------------------------------------------------- geometry

    def plan(
        self, cur_boxes: np.ndarray, image_size: tuple[int, int], out_size: tuple[int, int], rng: np.random.Generator
    ) -> AffinePlan:
        """Draw the geometric map for a frame of ``image_size = (W, H)`` whose people are ``cur_boxes [N, 4]``
        (full-res pixels), onto an output of ``out_size = (W, H)``."""
        s = self.settings
        img_w, img_h = image_size
        out_w, out_h = out_size
        fit = min(out_w / img_w, out_h / img_h)
        if not s.train:
            return AffinePlan(fit, (out_w - fit * img_w) / 2, (out_h - fit * img_h) / 2, False, out_size)
        heights = cur_boxes[:, 3] - cur_boxes[:, 1] if len(cur_boxes) else np.zeros(0)
        heights = heights[heights > 1]
        if len(heights):
            lo, hi = s.median_height_range
            target = math.exp(rng.uniform(math.log(lo), math.log(hi)))
            scale = target / float(np.median(heights))
        else:
            scale = fit * rng.uniform(*s.no_people_scale_range)
        scale = float(np.clip(scale, *s.scale_limits))
        flip = bool(rng.random() < s.flip_prob)
        lo_a, hi_a = s.aspect_range
        aspect = math.exp(rng.uniform(math.log(lo_a), math.log(hi_a))) if hi_a > lo_a else lo_a
        sw, sh = scale * aspect * img_w, scale * img_h
        # Crop origin (ox, oy) in the scaled image: inside it when it is larger than the output, otherwise the
        # whole image lies somewhere inside the output (padding around it).
        x_range = (0.0, sw - out_w) if sw >= out_w else (sw - out_w, 0.0)
        y_range = (0.0, sh - out_h) if sh >= out_h else (sh - out_h, 0.0)
        if len(cur_boxes) and rng.random() < s.person_crop_prob:
            b = cur_boxes[rng.integers(len(cur_boxes))]
            cx, cy = scale * aspect * (b[0] + b[2]) / 2, scale * (b[1] + b[3]) / 2
            x_range = self._intersect(x_range, (cx - out_w, cx))
            y_range = self._intersect(y_range, (cy - out_h, cy))
        ox = rng.uniform(*x_range) if x_range[1] > x_range[0] else x_range[0]
        oy = rng.uniform(*y_range) if y_range[1] > y_range[0] else y_range[0]
        return AffinePlan(scale, -ox, -oy, flip, out_size, aspect)

    @staticmethod
    def _intersect(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
        lo, hi = max(a[0], b[0]), min(a[1], b[1])
        return (lo, hi) if hi >= lo else a

    @staticmethod
    def _reduction(scale: float) -> int:
        """Largest decode reduction in {1, 2, 4, 8} that still leaves the image at least output resolution."""
        for f in (8, 4, 2):
            if scale * f <= 1.0:
                return f
        return 1

    @staticmethod
    def _warp(image: np.ndarray, m: np.ndarray, out_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """``[h, w, 3] uint8`` through ``m [2, 3]`` -> ``[H, W, 3] uint8`` (padding 128) and ``[H, W] bool`` valid."""
        warped = cv2.warpAffine(
            image, m, out_size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
            borderValue=(_PAD_U8, _PAD_U8, _PAD_U8),
        )
        ones = np.ones(image.shape[:2], dtype=np.uint8)
        valid = cv2.warpAffine(ones, m, out_size, flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=0)
        return warped, valid.astype(bool)

    def _tile(self, source: PairSource, out_size: tuple[int, int], rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Geometric part of one pair onto an ``out_size`` canvas: images ``[H, W, 3] uint8``, valid masks, boxes."""
        cur_rec, prev_rec = source.cur, source.prev
        preloaded: LoadedFrame | None = None
        if cur_rec.image_size is None or cur_rec.normalised:
            preloaded = load_frame(cur_rec, source.id_offset, cache=self.cache)
            full_size = (preloaded.image.shape[1], preloaded.image.shape[0])
            cur_boxes_full = preloaded.boxes
        else:
            full_size = cur_rec.image_size
            cur_boxes_full = cur_rec.boxes
        plan = self.plan(cur_boxes_full, full_size, out_size, rng)
        reduction = 1 if preloaded is not None else self._reduction(plan.min_scale)
        out: dict[str, np.ndarray] = {}
        cur = preloaded if preloaded is not None else load_frame(cur_rec, source.id_offset, reduction, self.cache)
        prev = cur if prev_rec is cur_rec else load_frame(prev_rec, source.id_offset, reduction, self.cache)
        for tag, frame in (("cur", cur), ("prev", prev)):
            h, w = frame.image.shape[:2]
            m = plan.matrix((w / full_size[0], h / full_size[1]))
            out[f"{tag}_image"], out[f"{tag}_valid"] = self._warp(frame.image, _pixel_centre_matrix(m), out_size)
            out[f"{tag}_boxes"] = transform_boxes(frame.boxes, m)
            out[f"{tag}_ids"] = frame.ids
            out[f"{tag}_ignore"] = transform_boxes(frame.ignore, m)
        return out

    # --------------------------------------------------------------------------------------------- photometry

    def _photometric_params(self, rng: np.random.Generator) -> dict[str, float]:
        s = self.settings
        params: dict[str, float] = {}
        if not s.train:
            return params
        if rng.random() < s.colour_prob:
            params["brightness"] = rng.uniform(1 - s.brightness, 1 + s.brightness)
            params["contrast"] = rng.uniform(1 - s.contrast, 1 + s.contrast)
            params["saturation"] = rng.uniform(1 - s.saturation, 1 + s.saturation)
            params["hue"] = rng.uniform(-s.hue, s.hue)
        if rng.random() < s.blur_prob:
            params["blur"] = rng.uniform(*s.blur_sigma)
        if rng.random() < s.jpeg_prob:
            params["jpeg"] = float(rng.integers(s.jpeg_quality[0], s.jpeg_quality[1] + 1))
        return params

    @staticmethod
    def _photometric(image: np.ndarray, params: dict[str, float]) -> np.ndarray:
        """Apply the drawn photometric changes to ``[H, W, 3] uint8`` BGR (deterministic given ``params``)."""
        if "brightness" in params:
            if params["saturation"] != 1.0 or params["hue"] != 0.0:
                hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
                hue = (hsv[:, :, 0].astype(np.int16) + int(round(params["hue"] * 180))) % 180
                hsv[:, :, 0] = hue.astype(np.uint8)
                hsv[:, :, 1] = np.clip(hsv[:, :, 1].astype(np.float32) * params["saturation"], 0, 255).astype(np.uint8)
                image = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
            v = np.arange(256, dtype=np.float32)
            lut = np.clip((v * params["brightness"] - 128.0) * params["contrast"] + 128.0, 0, 255).astype(np.uint8)
            image = cv2.LUT(image, lut)
        if "blur" in params:
            image = cv2.GaussianBlur(image, (0, 0), params["blur"])
        if "jpeg" in params:
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(params["jpeg"])])
            decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
            if decoded is not None:
                image = decoded
        return image

    # --------------------------------------------------------------------------------------------- assembling

    def __call__(self, sources: Sequence[PairSource], rng: np.random.Generator) -> AugmentedPair:
        """Augment one pair (``len(sources) == 1``) or a 4-tile mosaic of four pairs (``len(sources) == 4``)."""
        out_w, out_h = self.settings.output_size
        if len(sources) == 1:
            tiles = [((0, 0), self._tile(sources[0], (out_w, out_h), rng))]
        elif len(sources) == 4:
            sx = int(round(out_w * rng.uniform(0.3, 0.7)))
            sy = int(round(out_h * rng.uniform(0.3, 0.7)))
            corners = [(0, 0, sx, sy), (sx, 0, out_w, sy), (0, sy, sx, out_h), (sx, sy, out_w, out_h)]
            tiles = [((x0, y0), self._tile(src, (x1 - x0, y1 - y0), rng))
                     for src, (x0, y0, x1, y1) in zip(sources, corners, strict=True)]
        else:
            raise ValueError(f"PairAugmenter expects 1 pair or 4 (mosaic), got {len(sources)}")
        canvas: dict[str, np.ndarray] = {}
        parts: dict[str, list[np.ndarray]] = {
            k: [] for k in ("prev_boxes", "prev_ids", "cur_boxes", "cur_ids", "cur_ignore")
        }
        for tag in ("prev", "cur"):
            canvas[f"{tag}_image"] = np.full((out_h, out_w, 3), _PAD_U8, dtype=np.uint8)
            canvas[f"{tag}_valid"] = np.zeros((out_h, out_w), dtype=bool)
        for (x0, y0), tile in tiles:
            th, tw = tile["cur_image"].shape[:2]
            shift = np.array([x0, y0, x0, y0], dtype=np.float32)
            for tag in ("prev", "cur"):
                canvas[f"{tag}_image"][y0 : y0 + th, x0 : x0 + tw] = tile[f"{tag}_image"]
                canvas[f"{tag}_valid"][y0 : y0 + th, x0 : x0 + tw] = tile[f"{tag}_valid"]
            prev_boxes, prev_ids = self._keep_tracklets(tile["prev_boxes"], tile["prev_ids"], (tw, th))
            boxes, ids, ignore = self._keep_targets(tile["cur_boxes"], tile["cur_ids"], tile["cur_ignore"], (tw, th))
            parts["prev_boxes"].append(prev_boxes + shift)
            parts["prev_ids"].append(prev_ids)
            parts["cur_boxes"].append(boxes + shift)
            parts["cur_ids"].append(ids)
            parts["cur_ignore"].append(ignore + shift)
        merged = {k: np.concatenate(v) for k, v in parts.items()}
        s = self.settings
        if s.train and s.paste_prob > 0 and rng.random() < s.paste_prob:
            self._paste_people(canvas, merged, rng)
        params = self._photometric_params(rng)
        images = {tag: self._photometric(canvas[f"{tag}_image"], params) for tag in ("prev", "cur")}
        return AugmentedPair(
            prev_image=_to_tensor(images["prev"], canvas["prev_valid"]),
            image=_to_tensor(images["cur"], canvas["cur_valid"]),
            prev_boxes=merged["prev_boxes"].astype(np.float32).reshape(-1, 4),
            prev_ids=merged["prev_ids"].astype(np.int64),
            boxes=merged["cur_boxes"].astype(np.float32).reshape(-1, 4),
            ids=merged["cur_ids"].astype(np.int64),
            ignore=merged["cur_ignore"].astype(np.float32).reshape(-1, 4),
        )

    # ------------------------------------------------------------------------------------------- copy-paste

    def _paste_people(self, canvas: dict[str, np.ndarray], boxes: dict[str, np.ndarray],
                      rng: np.random.Generator) -> None:
        """Copy-paste small copies of the pair's people, in place.

        ``canvas``: ``prev_image`` / ``cur_image`` ``[H, W, 3] uint8`` and their ``*_valid`` masks; ``boxes``:
        ``prev_boxes``, ``prev_ids``, ``cur_boxes``, ``cur_ids``, ``cur_ignore`` (output pixels), extended here.
        A source is a frame-t person with a known identity whose t-1 box exists too, both whole inside the valid
        image. A copy at scale f < 1 maps ``p -> f * (p - c) + c'`` in both frames (c: the source's frame-t
        centre, c': the copy's), so it moves like the source, scaled. Copies land where they overlap no person,
        ignore region or earlier copy of frame t; they get identity -1 (no identity loss: the same person twice
        in one frame would contradict the identity classifier).
        """
        s = self.settings
        h, w = canvas["cur_image"].shape[:2]
        cur_b, cur_i = boxes["cur_boxes"].reshape(-1, 4), boxes["cur_ids"]
        prev_b, prev_i = boxes["prev_boxes"].reshape(-1, 4), boxes["prev_ids"]
        prev_of = {int(i): b for b, i in zip(prev_b, prev_i, strict=True) if i >= 0}
        sources = [(b, prev_of[int(i)]) for b, i in zip(cur_b, cur_i, strict=True)
                   if i >= 0 and int(i) in prev_of and b[3] - b[1] >= s.paste_min_source_height
                   and self._whole(b, canvas["cur_valid"]) and self._whole(prev_of[int(i)], canvas["prev_valid"])]
        if not sources:
            return
        originals = {tag: canvas[f"{tag}_image"].copy() for tag in ("prev", "cur")}
        taken = [cur_b, boxes["cur_ignore"].reshape(-1, 4)]
        new_cur: list[np.ndarray] = []
        new_prev: list[np.ndarray] = []
        for _ in range(int(rng.integers(s.paste_count[0], s.paste_count[1] + 1))):
            src_cur, src_prev = sources[int(rng.integers(len(sources)))]
            src_h = float(src_cur[3] - src_cur[1])
            lo, hi = s.paste_height_range
            target = math.exp(rng.uniform(math.log(lo), math.log(hi)))
            f = min(target, src_h) / src_h
            centre = np.array([(src_cur[0] + src_cur[2]) / 2, (src_cur[1] + src_cur[3]) / 2])
            for _attempt in range(10):
                dest = rng.uniform([0.0, 0.0], [w, h])
                dst_cur = self._scale_about(src_cur, centre, dest, f)
                dst_prev = self._scale_about(src_prev, centre, dest, f)
                if not (self._whole(dst_cur, canvas["cur_valid"]) and self._whole(dst_prev, canvas["prev_valid"])):
                    continue
                others = np.concatenate(taken + [np.array(new_cur, dtype=np.float32).reshape(-1, 4)])
                if len(others) and self._overlap(dst_cur, others).max() > 0.0:
                    continue
                self._blend(canvas["cur_image"], originals["cur"], src_cur, dst_cur)
                self._blend(canvas["prev_image"], originals["prev"], src_prev, dst_prev)
                new_cur.append(dst_cur)
                new_prev.append(dst_prev)
                break
        if new_cur:
            boxes["cur_boxes"] = np.concatenate([cur_b, np.array(new_cur, dtype=np.float32)])
            boxes["cur_ids"] = np.concatenate([cur_i, np.full(len(new_cur), -1, dtype=np.int64)])
            boxes["prev_boxes"] = np.concatenate([prev_b, np.array(new_prev, dtype=np.float32)])
            boxes["prev_ids"] = np.concatenate([prev_i, np.full(len(new_prev), -1, dtype=np.int64)])

    @staticmethod
    def _scale_about(box: np.ndarray, centre: np.ndarray, dest: np.ndarray, f: float) -> np.ndarray:
        """``box`` x1, y1, x2, y2 through ``p -> f * (p - centre) + dest``."""
        return np.concatenate([f * (box[:2] - centre) + dest, f * (box[2:] - centre) + dest]).astype(np.float32)

    @staticmethod
    def _whole(box: np.ndarray, valid: np.ndarray) -> bool:
        """The box lies inside the image and every pixel it touches is real image (not padding)."""
        h, w = valid.shape
        x1, y1, x2, y2 = (float(v) for v in box)
        if x1 < 0 or y1 < 0 or x2 > w or y2 > h or x2 - x1 < 2 or y2 - y1 < 2:
            return False
        return bool(valid[int(y1):int(math.ceil(y2)), int(x1):int(math.ceil(x2))].all())

    @staticmethod
    def _overlap(box: np.ndarray, others: np.ndarray) -> np.ndarray:
        """``[M]`` intersection areas of ``box`` grown by 2 pixels with ``others [M, 4]``."""
        m = 2.0
        ix = np.clip(np.minimum(box[2] + m, others[:, 2]) - np.maximum(box[0] - m, others[:, 0]), 0, None)
        iy = np.clip(np.minimum(box[3] + m, others[:, 3]) - np.maximum(box[1] - m, others[:, 1]), 0, None)
        return ix * iy

    @staticmethod
    def _blend(image: np.ndarray, original: np.ndarray, src: np.ndarray, dst: np.ndarray) -> None:
        """Resample ``original[src]`` onto ``image[dst]`` (boxes x1, y1, x2, y2) through a feathered ellipse
        inscribed in the box: the person is kept, most of the background around them is not."""
        sx, sy = (dst[2] - dst[0]) / (src[2] - src[0]), (dst[3] - dst[1]) / (src[3] - src[1])
        x0, y0 = int(math.floor(dst[0])), int(math.floor(dst[1]))
        x1, y1 = int(math.ceil(dst[2])), int(math.ceil(dst[3]))
        # source box coordinates -> the patch's box coordinates (OpenCV's pixel centres below)
        m = np.array([[sx, 0.0, dst[0] - sx * src[0] - x0], [0.0, sy, dst[1] - sy * src[1] - y0]], dtype=np.float64)
        patch = cv2.warpAffine(original, _pixel_centre_matrix(m), (x1 - x0, y1 - y0), flags=cv2.INTER_AREA,
                               borderMode=cv2.BORDER_REFLECT).astype(np.float32)
        ys, xs = np.mgrid[y0:y1, x0:x1] + 0.5
        cx, cy = (dst[0] + dst[2]) / 2, (dst[1] + dst[3]) / 2
        rx, ry = (dst[2] - dst[0]) / 2, (dst[3] - dst[1]) / 2
        r = np.sqrt(((xs - cx) / rx) ** 2 + ((ys - cy) / ry) ** 2)
        alpha = np.clip((1.1 - r) / 0.3, 0.0, 1.0)[:, :, None]  # 1 inside 0.8 of the radii, 0 beyond 1.1
        region = image[y0:y1, x0:x1].astype(np.float32)
        image[y0:y1, x0:x1] = np.rint(alpha * patch + (1.0 - alpha) * region).astype(np.uint8)

    def _keep_tracklets(
        self, boxes: np.ndarray, ids: np.ndarray, size: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray]:
        clipped = _clip(boxes, size)
        ok = ((clipped[:, 2] - clipped[:, 0]) >= self.settings.min_box_size) & (
            (clipped[:, 3] - clipped[:, 1]) >= self.settings.min_box_size
        )
        return clipped[ok], ids[ok]

    def _keep_targets(
        self, boxes: np.ndarray, ids: np.ndarray, ignore: np.ndarray, size: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = self.settings
        clipped = _clip(boxes, size)
        full = _areas(boxes)
        visible = np.where(full > 0, _areas(clipped) / np.maximum(full, 1e-6), 0.0)
        big = ((clipped[:, 2] - clipped[:, 0]) >= s.min_box_size) & ((clipped[:, 3] - clipped[:, 1]) >= s.min_box_size)
        keep = big & (visible >= s.min_visible_fraction)
        cut = ~keep & (_areas(clipped) > 0)
        ign = _clip(ignore, size)
        ign = ign[_areas(ign) > 0]
        return clipped[keep], ids[keep], np.concatenate([ign, clipped[cut]]).reshape(-1, 4)
