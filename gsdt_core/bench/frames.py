"""The benchmark's frames: the bundled TUD-Stadtmitte clip's JPEG bytes, decoded as the service decodes them, and
a comparison of the JPEG decoders importable here."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

SAMPLE_FRAMES = Path(__file__).resolve().parent.parent / "samples" / "TUD-Stadtmitte-141-179" / "img1"


def sample_jpegs(folder: Path = SAMPLE_FRAMES, limit: int | None = None) -> list[bytes]:
    """The JPEG bytes of a folder's frames, in name order (default: the bundled 39-frame TUD clip)."""
    files = sorted(folder.glob("*.jpg"))
    if not files:
        raise FileNotFoundError(f"no JPEG frames in {folder}")
    return [p.read_bytes() for p in files[:limit]]


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes -> BGR uint8 ``[H, W, 3]`` (OpenCV, as the service decodes)."""
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError("not a decodable image")
    return image


def _decoders() -> dict[str, Callable[[bytes], np.ndarray]]:
    """JPEG -> BGR uint8 decoders that are importable here: OpenCV always; simplejpeg and PyTurboJPEG if present."""
    out: dict[str, Callable[[bytes], np.ndarray]] = {"cv2.imdecode": decode_jpeg}
    try:
        import simplejpeg

        out["simplejpeg"] = lambda data: simplejpeg.decode_jpeg(data, colorspace="BGR")
    except ImportError:
        pass
    try:
        from turbojpeg import TurboJPEG

        tj = TurboJPEG()
        out["PyTurboJPEG"] = lambda data: tj.decode(data)  # BGR by default
    except (ImportError, RuntimeError, OSError):  # the wrapper needs the system libturbojpeg
        pass
    return out


def compare_decoders(jpegs: Sequence[bytes], rounds: int = 3) -> dict[str, dict[str, float]]:
    """Milliseconds per frame (best of ``rounds`` passes over ``jpegs``, this thread only) of each available
    decoder, and the largest pixel difference from OpenCV's output."""
    reference = [decode_jpeg(d) for d in jpegs]
    out: dict[str, dict[str, float]] = {}
    for name, fn in _decoders().items():
        best = float("inf")
        for _ in range(rounds):
            start = time.perf_counter()
            for d in jpegs:
                fn(d)
            best = min(best, (time.perf_counter() - start) / len(jpegs) * 1e3)
        diff = max(int(np.abs(fn(d).astype(np.int16) - r.astype(np.int16)).max())
                   for d, r in zip(jpegs, reference, strict=True))
        out[name] = {"ms_per_frame": best, "max_abs_diff_vs_cv2": float(diff)}
    return out


