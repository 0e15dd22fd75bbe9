"""Cut a frame range out of a MOT sequence as a sequence of its own (frames renumbered from 1).

Used for validation on held-out frames (e.g. TUD-Stadtmitte 141-179 when training on 1-140) and to make the
bundled sample clip.
"""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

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


def make_subsequence(seq_dir: Path, first: int, last: int, out_root: Path, copy_images: bool = False) -> Path:
    """Write ``out_root/<name>-<first>-<last>/`` with ``img1/`` (links or copies), ``gt/gt.txt`` and ``seqinfo.ini``.

    Frames ``first..last`` of ``seq_dir`` become frames ``1..last-first+1``; ground-truth rows outside the range are
    dropped. Returns the new sequence folder.
    """
    seq_dir = Path(seq_dir)
    info = read_seqinfo(seq_dir / "seqinfo.ini")
    if info.seq_length is not None and last > info.seq_length:
        raise ValueError(f"{seq_dir} has {info.seq_length} frames, asked for frames {first}-{last}")
    name = f"{info.name}-{first}-{last}"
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
        if copy_images:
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
                rows.append(",".join(parts))
        (out / "gt" / "gt.txt").write_text("\n".join(rows) + ("\n" if rows else ""))
    write_seqinfo(out / "seqinfo.ini", replace(info, name=name, seq_length=last - first + 1))
    return out
