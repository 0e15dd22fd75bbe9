"""Training samples: pairs of frames (t-1, t) of one sequence, the previous frame's people as noisy tracklets.

The GSDT network takes frame t, frame t-1 and the tracklets alive at t-1. At training time the tracklets are frame
t-1's ground-truth boxes made to look like a tracker's output: box jitter (log-normal size noise, centre shift
relative to the box size), randomly dropped tracklets (missed people) and a few spurious ones (boxes near people,
like false positives a tracker carries). Targets are frame t's people.

Frame t-1 is drawn 1..``max_frame_gap`` frames back (low frame rates and missed frames); at the start of a
sequence it is drawn forward instead (reversed motion is still plausible motion); a sequence of one still image
is paired with itself.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from torch.utils.data import Dataset

from gsdt_core.training.augment import AugmentedPair, PairAugmenter, PairSource
from gsdt_core.training.datasets import ConcatTrackingDataset, TrackingSource


@dataclass(frozen=True)
class PairSettings:
    """How pairs are drawn and how tracklets are spoilt.

    Attributes:
        max_frame_gap: k; frame t-1 is drawn uniformly 1..k frames before t.
        jitter_scale: std of the log of the width and height factors (0.05: about +-5%).
        jitter_shift: std of the centre shift, as a fraction of the box width (x) and height (y).
        drop_prob: probability that a tracklet is dropped.
        spurious_max: 0..spurious_max spurious tracklets (uniform) per pair, each near a random person.
        spurious_distance: centre distance of a spurious box from its person, in that person's box widths.
        min_box_size: tracklets thinner than this (input pixels) after jitter and clipping are dropped.
    """

    max_frame_gap: int = 3
    jitter_scale: float = 0.05
    jitter_shift: float = 0.05
    drop_prob: float = 0.1
    spurious_max: int = 2
    spurious_distance: tuple[float, float] = (0.5, 2.0)
    min_box_size: float = 2.0

    def __post_init__(self) -> None:
        if self.max_frame_gap < 1:
            raise ValueError(f"max_frame_gap must be >= 1, got {self.max_frame_gap}")
        if not 0.0 <= self.drop_prob <= 1.0:
            raise ValueError(f"drop_prob must be a probability in [0, 1], got {self.drop_prob}")
        if self.spurious_max < 0 or self.jitter_scale < 0 or self.jitter_shift < 0:
            raise ValueError(
                "spurious_max, jitter_scale and jitter_shift must be >= 0, got "
                f"{self.spurious_max}, {self.jitter_scale}, {self.jitter_shift}"
            )


def simulate_tracklets(
    boxes: np.ndarray,
    ids: np.ndarray,
    image_size: tuple[int, int],
    settings: PairSettings,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Make ground-truth boxes look like a tracker's tracklets.

    Args:
        boxes: ``[N, 4]`` x1, y1, x2, y2 frame t-1 people (input pixels).
        ids: ``[N] int64`` their identities.
        image_size: ``(W, H)``; tracklets are clipped to it.

    Returns:
        ``[T, 4] float32`` tracklet boxes and ``[T] int64`` identities, -1 for spurious tracklets.
    """
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    keep = rng.random(len(boxes)) >= settings.drop_prob
    kept, kept_ids = boxes[keep], ids[keep]
    w = kept[:, 2] - kept[:, 0]
    h = kept[:, 3] - kept[:, 1]
    cx = (kept[:, 0] + kept[:, 2]) / 2 + rng.normal(0.0, settings.jitter_shift, len(kept)) * w
    cy = (kept[:, 1] + kept[:, 3]) / 2 + rng.normal(0.0, settings.jitter_shift, len(kept)) * h
    w = w * np.exp(rng.normal(0.0, settings.jitter_scale, len(kept)))
    h = h * np.exp(rng.normal(0.0, settings.jitter_scale, len(kept)))
    out = [np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)]
    out_ids = [kept_ids]
    n_spurious = int(rng.integers(0, settings.spurious_max + 1)) if len(boxes) else 0
    for _ in range(n_spurious):
        b = boxes[rng.integers(len(boxes))]
        bw, bh = b[2] - b[0], b[3] - b[1]
        angle = rng.uniform(0, 2 * np.pi)
        dist = rng.uniform(*settings.spurious_distance) * bw
        sw, sh = bw * rng.uniform(0.7, 1.3), bh * rng.uniform(0.7, 1.3)
        scx = (b[0] + b[2]) / 2 + dist * np.cos(angle)
        scy = (b[1] + b[3]) / 2 + dist * np.sin(angle) * 0.5
        out.append(np.array([[scx - sw / 2, scy - sh / 2, scx + sw / 2, scy + sh / 2]]))
        out_ids.append(np.array([-1], dtype=np.int64))
    tracklets = np.concatenate(out).astype(np.float32).reshape(-1, 4)
    tracklet_ids = np.concatenate(out_ids).astype(np.int64)
    width, height = image_size
    tracklets[:, [0, 2]] = tracklets[:, [0, 2]].clip(0, width)
    tracklets[:, [1, 3]] = tracklets[:, [1, 3]].clip(0, height)
    big = ((tracklets[:, 2] - tracklets[:, 0]) >= settings.min_box_size) & (
        (tracklets[:, 3] - tracklets[:, 1]) >= settings.min_box_size
    )
    return tracklets[big], tracklet_ids[big]


class PairDataset(Dataset[AugmentedPair]):
    """Pairs (t-1, t) for every frame t of every sequence, augmented; item ``i`` is an ``AugmentedPair`` whose
    ``prev_boxes`` / ``prev_ids`` are the simulated tracklets.

    Deterministic: item ``i`` of epoch ``e`` draws from ``numpy.random.default_rng((seed, e, i))`` whatever the
    worker; call ``set_epoch`` at the start of each epoch.
    """

    def __init__(
        self,
        source: ConcatTrackingDataset | TrackingSource,
        augmenter: PairAugmenter,
        settings: PairSettings = PairSettings(),
        seed: int = 0,
        tracklet_noise: bool = True,
    ) -> None:
        self.source = source if isinstance(source, ConcatTrackingDataset) else ConcatTrackingDataset([source])
        self.augmenter = augmenter
        self.settings = settings
        self.seed = int(seed)
        self.tracklet_noise = tracklet_noise
        self.epoch = 0
        self.index: list[tuple[int, int]] = [
            (s, pos) for s, seq in enumerate(self.source.sequences) for pos in range(len(seq.sequence))
        ]
        if not self.index:
            raise ValueError(f"PairDataset: expected frames in {self.source.name!r}, found none")

    @property
    def num_identities(self) -> int:
        return self.source.num_identities

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.index)

    def pair_source(self, item: int, rng: np.random.Generator) -> PairSource:
        """The two frame records of item ``item`` (frame t-1 drawn with ``rng``)."""
        seq_idx, pos = self.index[item]
        entry = self.source.sequences[seq_idx]
        frames = entry.sequence.frames
        if len(frames) == 1:
            prev_pos = pos
        else:
            gap = int(rng.integers(1, self.settings.max_frame_gap + 1))
            prev_pos = pos - gap if pos - gap >= 0 else min(pos + gap, len(frames) - 1)
        return PairSource(prev=frames[prev_pos], cur=frames[pos], id_offset=entry.id_offset)

    def __getitem__(self, item: int) -> AugmentedPair:
        if not 0 <= item < len(self.index):
            raise IndexError(f"PairDataset index must be in [0, {len(self.index)}), got {item}")
        rng = np.random.default_rng((self.seed, self.epoch, item))
        sources = [self.pair_source(item, rng)]
        if self.augmenter.wants_mosaic(rng):
            sources += [self.pair_source(int(rng.integers(len(self.index))), rng) for _ in range(3)]
        pair = self.augmenter(sources, rng)
        if not self.tracklet_noise:
            return pair
        size = (pair.image.shape[2], pair.image.shape[1])
        tracklets, tracklet_ids = simulate_tracklets(pair.prev_boxes, pair.prev_ids, size, self.settings, rng)
        return dataclasses.replace(pair, prev_boxes=tracklets, prev_ids=tracklet_ids)
