"""Cut a frame range out of a MOT sequence as a sequence of its own (frames renumbered from 1).

Used for validation on held-out frames (e.g. TUD-Stadtmitte 141-179 when training on 1-140) and to make the
bundled sample clip. ``shrink`` makes a small-people view of the same frames: each frame scaled down and centred
on a canvas of the original size (filled with the frame's mean colour), boxes scaled alike -- TUD-Stadtmitte's
100-250 px people become the 45-110 px of a distant static camera.
"""

from __future__ import annotations

import shutil
from dataclasses import replace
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
    gt_src = seq_dir / "gt" / "gt.txt"
    if gt_src.is_file():
        (out / "gt").mkdir(exist_ok=True)
        rows = []
        for line in gt_src.read_text().splitlines():
            parts = line.strip().split(",")
            if len(parts) < 6:
                continue
            frame = int(float(parts[0]))
            if first <= frame <= last:
                parts[0] = str(frame - first + 1)
                if shrink is not None:
                    x, y, w, h = (float(v) for v in parts[2:6])
                    parts[2:6] = [f"{x * shrink + offset[0]:.2f}", f"{y * shrink + offset[1]:.2f}",
                                  f"{w * shrink:.2f}", f"{h * shrink:.2f}"]
                rows.append(",".join(parts))
        (out / "gt" / "gt.txt").write_text("\n".join(rows) + ("\n" if rows else ""))
    write_seqinfo(out / "seqinfo.ini", replace(info, name=name, seq_length=last - first + 1))
    return out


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
