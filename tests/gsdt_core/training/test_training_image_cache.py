"""The decoded-image cache: same pixels as a fresh decode, LRU eviction within its budget, not pickled."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from gsdt_core.training.datasets import FrameRange, MOTDataset, load_frame
from gsdt_core.training.image_cache import ImageCache


def test_cache_returns_the_decoded_pixels_and_evicts_least_recent(shared_data: Path) -> None:
    frames = MOTDataset([shared_data / "TUD-Stadtmitte"], keep=FrameRange(1, 3)).sequences[0].frames
    one = 480 * 640 * 3
    cache = ImageCache(2 * one)
    first = load_frame(frames[0], cache=cache)
    again = load_frame(frames[0], cache=cache)
    assert again.image is first.image and cache.hits == 1 and cache.misses == 1
    np.testing.assert_array_equal(again.image, load_frame(frames[0]).image)
    with pytest.raises(ValueError):
        again.image[0, 0, 0] = 0  # read-only: a caller cannot spoil the cached copy
    load_frame(frames[1], cache=cache)
    load_frame(frames[0], cache=cache)  # frame 1 becomes the most recent
    load_frame(frames[2], cache=cache)  # evicts frame 2
    assert len(cache) == 2 and cache.bytes == 2 * one
    assert cache.get(frames[1].image_path, 1) is None
    assert cache.get(frames[0].image_path, 1) is not None
    half = load_frame(frames[0], reduction=2, cache=cache)
    assert half.image.shape == (240, 320, 3)  # another reduction is another entry
    restored = pickle.loads(pickle.dumps(cache))
    assert restored.max_bytes == cache.max_bytes and len(restored) == 0
    off = ImageCache(0)
    load_frame(frames[0], cache=off)
    assert len(off) == 0
