"""A bounded least-recently-used cache of decoded training images (JPEG decoding dominates pair loading).

Each process (each ``DataLoader`` worker) holds its own cache; keep workers alive across epochs
(``persistent_workers=True``) for it to pay off.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np


class ImageCache:
    """Decoded images keyed by ``(path, reduction)``, at most ``max_bytes`` in all (0 = cache nothing).

    Cached arrays are marked read-only: callers must not write into them.
    """

    def __init__(self, max_bytes: int) -> None:
        if max_bytes < 0:
            raise ValueError(f"ImageCache max_bytes must be >= 0, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self.bytes = 0
        self.hits = 0
        self.misses = 0
        self._items: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()

    def __getstate__(self) -> dict[str, int]:
        """Pickling (a ``DataLoader`` worker started by spawn) carries the budget, not the images."""
        return {"max_bytes": self.max_bytes}

    def __setstate__(self, state: dict[str, int]) -> None:
        ImageCache.__init__(self, int(state["max_bytes"]))

    def __len__(self) -> int:
        return len(self._items)

    def get(self, path: Path, reduction: int) -> np.ndarray | None:
        key = (str(path), int(reduction))
        image = self._items.get(key)
        if image is None:
            self.misses += 1
            return None
        self._items.move_to_end(key)
        self.hits += 1
        return image

    def put(self, path: Path, reduction: int, image: np.ndarray) -> None:
        if image.nbytes > self.max_bytes:
            return
        key = (str(path), int(reduction))
        if key in self._items:
            return
        image.setflags(write=False)
        self._items[key] = image
        self.bytes += image.nbytes
        while self.bytes > self.max_bytes:
            _, old = self._items.popitem(last=False)
            self.bytes -= old.nbytes
