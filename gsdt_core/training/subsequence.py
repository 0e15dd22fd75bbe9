"""Cut a frame range out of a MOT sequence as a sequence of its own (frames renumbered from 1).

Used for validation on held-out frames (e.g. TUD-Stadtmitte 141-179 when training on 1-140) and to make the
bundled sample clip. ``shrink`` makes a small-people view of the same frames: each frame scaled down and centred
on a canvas of the original size (filled with the frame's mean colour), boxes scaled alike -- TUD-Stadtmitte's
100-250 px people become the 45-110 px of a distant static camera. :func:`make_camera_view` makes a moving-camera
view: a window of each frame that pans or shakes, boxes moved with it.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable
from dataclasses import replace
from enum import Enum
from pathlib import Path

import cv2
import numpy as np

from gsdt_core.io.seqinfo import read_seqinfo, write_seqinfo


def parse_range_spec(spec: str) -> tuple[Path, int | None, int | None]:
    """``PATH[:FIRST-LAST]`` -> (path, first, last); no range -> (path, None, None)."""
    if ":" in spec:
        path, rng = spec.rsplit(":", 1)
        try:
            first, last = (int(v) for v in rng.split("-"))
        except ValueError:
            raise ValueError(f"expected PATH:FIRST-LAST (e.g. TUD-Stadtmitte:141-179), got {spec!r}") from None
        if not 1 <= first <= last:
            raise ValueError(f"frame range must satisfy 1 <= FIRST <= LAST, got {first}-{last}")
        return Path(path), first, last
    return Path(spec), None, None


def make_subsequence(seq_dir: Path, first: int, last: int, out_root: Path, copy_images: bool = False,
                     shrink: float | None = None) -> Path:
    """Write ``out_root/<name>-<first>-<last>/`` with ``img1/`` (links or copies), ``gt/gt.txt`` and ``seqinfo.ini``.

    Frames ``first..last`` of ``seq_dir`` become frames ``1..last-first+1``; ground-truth rows outside the range are
    dropped. ``shrink`` (0 < f < 1): frames are scaled by f and centred on a canvas of the original size, ground
    truth boxes (x, y, w, h) mapped alike; the folder is named ``<name>-<first>-<last>-x<f>``. Returns the folder.
    """
    seq_dir = Path(seq_dir)
    info = read_seqinfo(seq_dir / "seqinfo.ini")
    if info.seq_length is not None and last > info.seq_length:
        raise ValueError(f"{seq_dir} has {info.seq_length} frames, asked for frames {first}-{last}")
    if shrink is not None and not 0.0 < shrink < 1.0:
        raise ValueError(f"shrink must be in (0, 1), got {shrink}")
    name = f"{info.name}-{first}-{last}" + (f"-x{shrink:g}" if shrink is not None else "")
    offset = (0.0, 0.0)
    out = Path(out_root) / name
    img_out = out / "img1"
    img_out.mkdir(parents=True, exist_ok=True)
    for new, old in enumerate(range(first, last + 1), start=1):
        src = (seq_dir / info.im_dir / f"{old:06d}{info.im_ext}").resolve()
        if not src.is_file():
            raise FileNotFoundError(f"frame {old} of {seq_dir} is missing: {src}")
        dst = img_out / f"{new:06d}{info.im_ext}"
        if dst.exists() or dst.is_symlink():
            dst.unlink()
        if shrink is not None:
            offset = _write_shrunk(src, dst, shrink)
        elif copy_images:
            shutil.copyfile(src, dst)
        else:
            dst.symlink_to(src)
    factor = shrink if shrink is not None else 1.0

    def shrunk(k: int, box: Box) -> Box:  # every frame alike: scaled by the factor, centred (offset)
        x, y, w, h = box
        return x * factor + offset[0], y * factor + offset[1], w * factor, h * factor

    _write_ground_truth(seq_dir, first, last, out, shrunk if shrink is not None else None)
    write_seqinfo(out / "seqinfo.ini", replace(info, name=name, seq_length=last - first + 1))
    return out


Box = tuple[float, float, float, float]  # x, y, w, h pixels


def _write_ground_truth(seq_dir: Path, first: int, last: int, out: Path,
                        move: Callable[[int, Box], Box | None] | None) -> None:
    """``seq_dir/gt/gt.txt``'s rows of frames ``first..last`` as ``out/gt/gt.txt``, renumbered from 1; with
    ``move(frame - first, box)`` each box where the view shows it (2 decimals; None: no longer seen, dropped),
    without it each row's text as it was. Nothing where the sequence has no ground truth."""
    gt_src = seq_dir / "gt" / "gt.txt"
    if not gt_src.is_file():
        return
    rows = []
    for line in gt_src.read_text().splitlines():
        parts = line.strip().split(",")
        if len(parts) < 6:
            continue
        frame = int(float(parts[0]))
        if not first <= frame <= last:
            continue
        parts[0] = str(frame - first + 1)
        if move is not None:
            x, y, w, h = (float(v) for v in parts[2:6])
            moved = move(frame - first, (x, y, w, h))
            if moved is None:
                continue
            parts[2:6] = [f"{v:.2f}" for v in moved]
        rows.append(",".join(parts))
    (out / "gt").mkdir(exist_ok=True)
    (out / "gt" / "gt.txt").write_text("\n".join(rows) + ("\n" if rows else ""))


def _write_shrunk(src: Path, dst: Path, factor: float) -> tuple[float, float]:
    """Write ``src`` scaled by ``factor`` and centred on a canvas of its own size; returns the (x, y) offset of
    the scaled image in the canvas (a box maps as ``x * factor + offset``)."""
    image = cv2.imread(str(src), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"cannot read image {src}")
    h, w = image.shape[:2]
    sw, sh = max(1, round(w * factor)), max(1, round(h * factor))
    small = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA)
    canvas = np.empty_like(image)
    canvas[:] = image.reshape(-1, 3).mean(axis=0).round().astype(np.uint8)
    x0, y0 = (w - sw) // 2, (h - sh) // 2
    canvas[y0:y0 + sh, x0:x0 + sw] = small
    if not cv2.imwrite(str(dst), canvas, [cv2.IMWRITE_JPEG_QUALITY, 95]):
        raise OSError(f"cannot write {dst}")
    # the scaled image covers [x0, x0 + sw): box coordinates scale by sw / w (= factor up to rounding)
    return float(x0), float(y0)


class CameraPath(str, Enum):
    """How the window of a moving-camera view (:func:`make_camera_view`) moves over the frames."""

    STILL = "still"  # the window where the others are centred, fixed: their baseline
    PAN = "pan"  # a sweep to and fro: x 64 px and y 24 px about the centre, periods 20 and 13 frames
    SHAKE = "shake"  # a hand-held camera: up to 16 px each way, drawn anew each frame (seed 0)


def camera_offsets(path: CameraPath, count: int, margin: tuple[int, int]) -> list[tuple[int, int]]:
    """``count`` top-left corners ``(x, y)`` of the window within ``margin`` (the frame's size minus the
    window's), one a frame, along ``path``. A pan moves up to ~20 px a frame, a shake up to 32."""
    mx, my = margin
    cx, cy = mx / 2, my / 2
    rng = np.random.default_rng(0)
    out = []
    for k in range(count):
        if path is CameraPath.PAN:
            x, y = cx + min(64, cx) * math.sin(2 * math.pi * k / 20), cy + min(24, cy) * math.sin(2 * math.pi * k / 13)
        elif path is CameraPath.SHAKE:
            x, y = cx + rng.uniform(-1, 1) * min(16, cx), cy + rng.uniform(-1, 1) * min(16, cy)
        else:
            x, y = cx, cy
        out.append((int(round(x)), int(round(y))))
    return out


def make_camera_view(seq_dir: Path, first: int, last: int, out_root: Path, path: CameraPath | str,
                     size: tuple[int, int] = (512, 384)) -> Path:
    """A moving-camera view of frames ``first..last`` of ``seq_dir``: each frame a ``size`` (width, height)
    window of the original, the window moving along ``path`` (:func:`camera_offsets`), as a camera that pans or
    shakes sees the same street; ground-truth boxes moved with the window, cut to it, and dropped when less than
    half of one is inside. Written as ``out_root/<name>-<first>-<last>-<path>/`` (``img1/`` JPEG 95, ``gt/``,
    ``seqinfo.ini``); returns the folder. What camera-motion compensation (``StreamOptions.camera_motion``) is
    measured on; ``still`` is its baseline, the same windows without the motion."""
    seq_dir, path = Path(seq_dir), CameraPath(path)
    info = read_seqinfo(seq_dir / "seqinfo.ini")
    width, height = size
    if info.im_width is None or info.im_height is None or width > info.im_width or height > info.im_height:
        raise ValueError(f"{seq_dir}: a {width}x{height} window needs frames at least that large "
                         f"(seqinfo says {info.im_width}x{info.im_height})")
    offsets = camera_offsets(path, last - first + 1, (info.im_width - width, info.im_height - height))
    name = f"{info.name}-{first}-{last}-{path.value}"
    out = Path(out_root) / name
    (out / "img1").mkdir(parents=True, exist_ok=True)
    for k, (x, y) in enumerate(offsets):
        src = seq_dir / info.im_dir / f"{first + k:06d}{info.im_ext}"
        image = cv2.imread(str(src), cv2.IMREAD_COLOR)
        if image is None:
            raise FileNotFoundError(f"frame {first + k} of {seq_dir} is missing or unreadable: {src}")
        if not cv2.imwrite(str(out / "img1" / f"{k + 1:06d}.jpg"), image[y:y + height, x:x + width],
                           [cv2.IMWRITE_JPEG_QUALITY, 95]):
            raise OSError(f"cannot write frame {k + 1} of {out}")

    def windowed(k: int, box: Box) -> Box | None:
        (x, y), (left, top, w, h) = offsets[k], box
        x1, y1 = max(left - x, 0.0), max(top - y, 0.0)
        x2, y2 = min(left - x + w, width), min(top - y + h, height)
        if x2 <= x1 or y2 <= y1 or (x2 - x1) * (y2 - y1) < 0.5 * w * h:
            return None  # less than half of it inside the window
        return x1, y1, x2 - x1, y2 - y1

    _write_ground_truth(seq_dir, first, last, out, windowed)
    write_seqinfo(out / "seqinfo.ini", replace(info, name=name, seq_length=last - first + 1, im_width=width,
                                                im_height=height, im_ext=".jpg"))
    return out
