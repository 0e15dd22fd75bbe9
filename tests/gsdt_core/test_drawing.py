"""gsdt_core.drawing: the tracks' paths (Trails) and how a frame is drawn, on a real frame of the bundled clip."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from gsdt_core.drawing import Trails, draw_tracks, id_colour
from gsdt_core.pipeline import FrameResult, TrackResult

FRAME = Path(__file__).resolve().parents[2] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179" / "img1" / "000001.jpg"


def frame(index: int, *tracks: tuple[int, float, float]) -> FrameResult:
    """A frame whose tracks are (id, x of the box's middle, y of its bottom), boxes 20 px wide and 60 tall."""
    return FrameResult(index, [TrackResult(i, (x - 10.0, y - 60.0, x + 10.0, y), 0.9, "tracked") for i, x, y in tracks])


def test_a_path_is_the_feet_oldest_first_and_holds_its_last_points() -> None:
    trails = Trails(points=3)
    for t in range(1, 6):
        paths = trails.update(frame(t, (1, 100.0 + 10 * t, 200.0)))
    assert paths == {1: ((130.0, 200.0), (140.0, 200.0), (150.0, 200.0))}


def test_the_paths_returned_are_the_frames_own() -> None:
    trails = Trails()
    first = trails.update(frame(1, (1, 100.0, 200.0), (2, 300.0, 200.0)))
    second = trails.update(frame(2, (1, 110.0, 200.0)))
    assert first == {1: ((100.0, 200.0),), 2: ((300.0, 200.0),)}  # not changed by the later frame
    assert second == {1: ((100.0, 200.0), (110.0, 200.0))}  # only the frame's tracks


def test_a_track_gone_for_forget_after_frames_is_forgotten_and_the_trails_stay_bounded() -> None:
    trails = Trails(points=30, forget_after=5)
    trails.update(frame(1, (7, 50.0, 50.0)))
    for t in range(2, 6):
        trails.update(frame(t))
    assert len(trails) == 1  # gone 4 frames: kept, as a lost track may come back
    trails.update(frame(6))
    assert len(trails) == 0
    assert trails.update(frame(7, (7, 60.0, 60.0))) == {7: ((60.0, 60.0),)}  # seen again: a new path
    for t in range(8, 2000):  # a long stream of ever new ids: only the recent ones are held
        trails.update(frame(t, (t, 100.0, 100.0), (t + 10_000, 200.0, 200.0)))
    assert len(trails) == 2 * 5


@pytest.mark.parametrize(("kwargs", "match"), [({"points": 0}, "points must be at least 1, got 0"),
                                               ({"forget_after": 0}, "forget_after must be at least 1, got 0")])
def test_bad_bounds_are_refused(kwargs: dict[str, int], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Trails(**kwargs)


def test_a_path_is_drawn_under_its_box_in_the_tracks_colour() -> None:
    image = cv2.imread(str(FRAME))
    trails = Trails()
    for t, x in enumerate(range(100, 400, 20), start=1):  # walking right along y = 400
        paths = trails.update(result := frame(t, (5, float(x), 400.0)))
    drawn = draw_tracks(image, result, trails=paths)
    plain = draw_tracks(image, result)
    colour = np.array(id_colour(5))
    row = drawn[399:402, 120:350].reshape(-1, 3)  # along the path, left of the box (x 370-390)
    assert (np.abs(row.astype(int) - colour).sum(axis=1) < 40).mean() > 0.3
    assert (plain[399:402, 120:350] == image[399:402, 120:350]).all()  # no path without trails
    np.testing.assert_array_equal(draw_tracks(image, result, trails={5: ((100.0, 400.0),)}), plain)  # one point
    assert (image == cv2.imread(str(FRAME))).all()  # drawn on copies
