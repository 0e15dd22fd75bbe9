"""Video files and frames made here for tests: a Motion-JPEG AVI of real frames, a copy with one frame damaged, and
the bundled frame's people walking one way across a fixed camera's view."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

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


def people_of(frame: np.ndarray) -> list[np.ndarray]:
    """The people wholly inside ``frame``, the bundled clip's first, cut out at their ground-truth boxes (six of
    them, 141-177 px tall)."""
    gt = np.loadtxt(SAMPLE_FRAMES.parent / "gt" / "gt.txt", delimiter=",")
    crops = []
    rows, cols = frame.shape[:2]
    for left, top, width, height in gt[gt[:, 0] == 1][:, 2:6].astype(int):
        if left >= 0 and top >= 0 and left + width <= cols and top + height <= rows:
            crops.append(frame[top:top + height, left:left + width].copy())
    return crops


def walking_past(background: np.ndarray, people: list[np.ndarray], step: int,
                 count: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """``background`` with ``count`` of ``people`` (in turn) pasted in a row 70 px apart, all ``step`` px to the
    right of where they start (those past the right edge left out): the image and their boxes ``[N, 4]`` (x1, y1,
    x2, y2)."""
    image, boxes = background.copy(), []
    for i in range(count):
        person = people[i % len(people)]
        h, w = person.shape[:2]
        x, y = 20 + 70 * i + step, 300 - h + 40 * (i % 3)
        if x + w > image.shape[1]:
            continue
        image[y:y + h, x:x + w] = person
        boxes.append((x, y, x + w, y + h))
    return image, np.array(boxes, dtype=np.float64)
