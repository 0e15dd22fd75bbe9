"""Counters on a moving camera (``StreamCounters.follow_camera``): a line keeps its place in the scene, so a person
standing still is not counted as the camera pans past them and one who walks across it is; where the line now
stands in the image; snapshots, reconfiguring and a damaged motion."""

from __future__ import annotations

import numpy as np
import pytest

from gsdt_core.counting import CounterKind, CounterSpec, StreamCounters

# a vertical line drawn top to bottom at x = 300: its right-hand side (as seen on the image, y down) is x < 300
LINE = CounterSpec("door", CounterKind.LINE, ((300.0, 0.0), (300.0, 480.0)))
ZONE = CounterSpec("hall", CounterKind.ZONE, ((250.0, 300.0), (350.0, 300.0), (350.0, 480.0), (250.0, 480.0)))


def shift(dx: float, dy: float = 0.0) -> np.ndarray:
    """The camera's motion ``[2, 3]`` (the previous frame's pixels -> this one's) where the image moved by dx, dy."""
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])


def feet(x: float, y: float = 400.0) -> tuple[float, float, float, float]:
    return x - 10, y - 60, x + 10, y


def pan(counters: StreamCounters, scene_xs: list[float], step: float, follow: bool) -> int:
    """A camera panning right by ``step`` px a frame (the image moves left) past one person whose feet stand at
    ``scene_xs[k]`` in the first frame's pixels in frame k: the events counted."""
    events = 0
    for k, x in enumerate(scene_xs):
        if follow and k:
            counters.follow_camera(shift(-step))
        events += len(counters.update([(1, feet(x - step * k))], {1}))
    return events


def test_a_person_standing_still_is_not_counted_as_the_camera_pans_past() -> None:
    standing = [340.0] * 12  # 40 px right of the line in the scene; the pan takes them 80 px left in the image
    assert pan(StreamCounters([LINE]), standing, 8.0, follow=False) == 1  # in the image's pixels: "crossed"
    counters = StreamCounters([LINE])
    assert pan(counters, standing, 8.0, follow=True) == 0
    (totals,) = counters.totals()
    assert np.asarray(totals.points) == pytest.approx(np.array([[212.0, 0.0], [212.0, 480.0]]))  # where it is now
    assert totals.to_dict()["points"] == [[212.0, 0.0], [212.0, 480.0]]


def test_a_person_walking_across_the_line_in_the_scene_is_counted_once() -> None:
    walking = [340.0 - 8.0 * k for k in range(12)]  # 340 -> 252 in the scene, while the camera pans 8 px a frame
    counters = StreamCounters([LINE])
    assert pan(counters, walking, 8.0, follow=True) == 1
    (totals,) = counters.totals()
    assert (totals.entered, totals.exited) == (1, 0)  # right to left of a top-down line: into its right-hand side


def test_a_zone_follows_the_scene_too() -> None:
    inside = [300.0] * 12  # inside the zone in the scene; the pan takes them out of it in the image
    counters = StreamCounters([ZONE])
    assert pan(counters, inside, 8.0, follow=True) == 0
    assert counters.totals()[0].inside == 1
    assert pan(StreamCounters([ZONE]), inside, 8.0, follow=False) == 1  # "exited", in the image's pixels


def test_a_counter_that_never_moved_reports_no_points() -> None:
    counters = StreamCounters([LINE])
    counters.update([(1, feet(100.0))], {1})
    assert counters.totals()[0].points is None and counters.totals()[0].to_dict()["points"] is None


def test_the_place_in_the_scene_survives_a_snapshot_and_a_reconfigure() -> None:
    first = StreamCounters([LINE, ZONE])
    pan(first, [340.0] * 6, 8.0, follow=True)
    restored = StreamCounters.from_dict([LINE, ZONE], first.to_dict())
    assert [t.points for t in restored.totals()] == [t.points for t in first.totals()]
    for counters in (first, restored):
        counters.follow_camera(shift(-8.0))
    assert restored.to_dict() == first.to_dict()

    moved = CounterSpec("door", CounterKind.LINE, ((310.0, 0.0), (310.0, 480.0)))
    restored.reconfigure([moved, ZONE])  # a changed counter is drawn on the last frame counted; the other stays
    restored.update([(1, feet(200.0))], {1})
    door, hall = restored.totals()
    assert door.points is None
    assert np.asarray(hall.points) == pytest.approx(np.asarray(ZONE.points) - [48.0, 0.0])


def test_a_snapshot_from_before_reads_as_drawn_and_a_damaged_one_is_refused() -> None:
    counters = StreamCounters([LINE])
    counters.follow_camera(shift(5.0))
    blob = counters.to_dict()
    old = {**blob, "counters": [{k: v for k, v in blob["counters"][0].items() if k != "to_drawn"}]}
    assert StreamCounters.from_dict([LINE], old).totals()[0].points is None
    for bad in ([1.0, 0.0, 0.0, 0.0, 0.0, 0.0], [float("nan")] * 6, [1.0, 2.0]):
        damaged = {**blob, "counters": [{**blob["counters"][0], "to_drawn": bad}]}
        with pytest.raises(ValueError, match="door"):
            StreamCounters.from_dict([LINE], damaged)


def test_a_singular_motion_is_refused_and_changes_nothing() -> None:
    counters = StreamCounters([LINE])
    counters.follow_camera(shift(4.0))
    before = counters.to_dict()
    with pytest.raises(ValueError, match="invertible"):
        counters.follow_camera(np.zeros((2, 3)))
    assert counters.to_dict() == before


def test_unfollow_reads_the_counters_as_drawn_again() -> None:
    counters = StreamCounters([LINE])
    counters.follow_camera(shift(4.0))
    counters.unfollow_camera()
    assert counters.totals()[0].points is None

