"""Video files made here for source tests: a Motion-JPEG AVI of real frames, and a copy with one frame damaged."""

from __future__ import annotations

import re
from pathlib import Path

import cv2

SAMPLE_FRAMES = Path(__file__).resolve().parents[1] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179" / "img1"


def write_mjpeg_avi(path: Path, frames: int | None = None, fps: float = 25.0) -> Path:
    """The bundled TUD-Stadtmitte clip's first ``frames`` frames (None: all 39) as a Motion-JPEG AVI at ``path``:
    each frame its own JPEG, so damaging one leaves the others decodable."""
    images = [cv2.imread(str(p)) for p in sorted(SAMPLE_FRAMES.glob("*.jpg"))[:frames]]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, images[0].shape[1::-1])
    for image in images:
        writer.write(image)
    writer.release()
    return path


def damage_frame(clip: Path, frame: int, out: Path) -> Path:
    """A copy of a Motion-JPEG AVI at ``out`` with frame ``frame``'s JPEG header zeroed (what a bad sector or a
    broken upload leaves): that frame cannot be decoded."""
    data = bytearray(clip.read_bytes())
    starts = [m.start() for m in re.finditer(rb"\xff\xd8\xff", bytes(data))]
    at = starts[frame - 1]
    data[at:at + 600] = bytes(600)
    out.write_bytes(bytes(data))
    return out
