"""Counting lines and zones on tracks: which way a line was crossed, once per crossing however a box jitters,
crossings while a track was lost, zones entered, exited and occupied, bounded memory, and snapshots."""

from __future__ import annotations

from collections.abc import Sequence

import pytest

from gsdt_core.counting import Anchor, CounterKind, CounterSpec, StreamCounters

# a horizontal line drawn left to right at y = 100 between x = 0 and x = 200: its right-hand side is below it
LINE = CounterSpec("door", CounterKind.LINE, ((0.0, 100.0), (200.0, 100.0)))


def feet(x: float, y: float, w: float = 20.0, h: float = 60.0) -> tuple[float, float, float, float]:
    """A box whose bottom middle (the default anchor) is at (x, y)."""
    return x - w / 2, y - h, x + w / 2, y


def run(counters: StreamCounters, frames: Sequence[dict[int, tuple[float, float] | None]]
        ) -> list[list[tuple[str, int, str]]]:
    """Each frame: track id -> its feet (x, y), or None while the track is lost (live but not tracked)."""
    out = []
    for frame in frames:
        tracked = [(t, feet(*p)) for t, p in frame.items() if p is not None]
        out.append([(c.counter, c.track_id, c.event.value) for c in counters.update(tracked, set(frame))])
    return out


def test_a_line_counts_each_way_it_is_crossed() -> None:
    counters = StreamCounters([LINE])
    events = run(counters, [{1: (50, 60), 2: (150, 140)}, {1: (52, 90), 2: (150, 120)},
                            {1: (55, 110), 2: (149, 95)}, {1: (56, 150), 2: (148, 60)}])
    assert events == [[], [], [("door", 1, "entered"), ("door", 2, "exited")], []]
    (totals,) = counters.totals()
    assert (totals.name, totals.kind, totals.entered, totals.exited, totals.inside) == ("door", CounterKind.LINE,
                                                                                        1, 1, None)


def test_a_box_jittering_on_the_line_counts_once() -> None:
    counters = StreamCounters([LINE])  # margin 2 px
    ys = [80, 99, 101, 99.5, 100.8, 99, 101.5, 120, 101, 99.2, 130]
    events = run(counters, [{7: (100, y)} for y in ys])
    assert [e for frame in events for e in frame] == [("door", 7, "entered")]
    no_margin = StreamCounters([CounterSpec("door", "line", LINE.points, margin=0)])  # type: ignore[arg-type]
    assert sum(len(f) for f in run(no_margin, [{7: (100, y)} for y in ys])) == 7  # every flip counted


def test_only_crossings_between_the_lines_ends_count() -> None:
    counters = StreamCounters([LINE])
    # track 1 walks round the right end (x > 200) from above to below; track 2 crosses within it
    events = run(counters, [{1: (260, 50), 2: (190, 50)}, {1: (260, 150), 2: (199, 150)}])
    assert events[1] == [("door", 2, "entered")]
    # track 1, below now, walks back under the line and up across it: an exit
    assert run(counters, [{1: (150, 150)}, {1: (150, 50)}]) == [[], [("door", 1, "exited")]]


def test_a_track_lost_while_it_crossed_is_counted_when_seen_again() -> None:
    counters = StreamCounters([LINE])
    events = run(counters, [{3: (100, 40)}, {3: None}, {3: None}, {3: (110, 170)}])
    assert events == [[], [], [], [("door", 3, "entered")]]


def test_ended_tracks_are_forgotten() -> None:
    counters = StreamCounters([LINE, CounterSpec("hall", CounterKind.ZONE, ((0, 0), (80, 0), (80, 50), (0, 50)))])
    run(counters, [{t: (10.0 + t, 20.0) for t in range(1, 41)}])
    assert [len(c["sides"]) for c in counters.to_dict()["counters"]] == [40, 40]
    run(counters, [{41: (10, 20)}])  # the 40 tracks ended: only track 41 is live
    assert [len(c["sides"]) for c in counters.to_dict()["counters"]] == [1, 1]


def test_a_zone_counts_entries_exits_and_who_is_inside() -> None:
    # an L-shaped (concave) zone: the square 0..100 without its top-right quarter
    zone = CounterSpec("shop", CounterKind.ZONE, ((0, 0), (50, 0), (50, 50), (100, 50), (100, 100), (0, 100)))
    counters = StreamCounters([zone])
    events = run(counters, [
        {1: (25, 25), 2: (75, 25), 3: (150, 75)},  # 1 first seen inside; 2 in the notch (outside); 3 outside
        {1: (25, 30), 2: (75, 75), 3: (90, 75)},   # 2 steps down into the zone, 3 walks in from the right
        {1: (-20, 30), 2: (75, 75), 3: (90, 75)},  # 1 leaves to the left
    ])
    assert events == [[], [("shop", 2, "entered"), ("shop", 3, "entered")], [("shop", 1, "exited")]]
    (totals,) = counters.totals()
    assert (totals.entered, totals.exited, totals.inside) == (2, 1, 2)
    run(counters, [{2: None, 3: (90, 75)}])  # 2 lost: not counted as inside while it is not seen
    assert counters.totals()[0].inside == 1


def test_a_zone_exit_says_how_long_the_track_was_inside() -> None:
    zone = CounterSpec("queue", CounterKind.ZONE, ((0, 0), (100, 0), (100, 100), (0, 100)))
    counters = StreamCounters([zone], fps=10.0)
    frames: list[dict[int, tuple[float, float] | None]] = [
        {1: (150, 50), 2: (50, 50)},  # 1 outside, 2 first seen inside
        {1: (90, 50), 2: (50, 50)},   # 1 enters (frame 2)
        {1: None, 2: (50, 50)},       # 1 lost inside: its time goes on
        {1: (80, 50), 2: (150, 50)},  # 2 leaves after 3 frames since it was first seen
        {1: (50, 50)},
        {1: (120, 50)},               # 1 leaves: 4 frames after it entered
    ]
    got = []
    for frame in frames:
        tracked = [(t, feet(*p)) for t, p in frame.items() if p is not None]
        got.append([(c.track_id, c.event.value, c.dwell_s) for c in counters.update(tracked, set(frame))])
    assert got == [[], [(1, "entered", None)], [], [(2, "exited", 0.3)], [], [(1, "exited", 0.4)]]
    # a line's crossings have no dwell; a snapshot keeps the entry frames
    restored = StreamCounters.from_dict([zone], StreamCounters([zone], fps=10.0).to_dict(), fps=10.0)
    assert restored.fps == 10.0
    half = StreamCounters([zone], fps=10.0)
    for frame in frames[:3]:
        half.update([(t, feet(*p)) for t, p in frame.items() if p is not None], set(frame))
    again = StreamCounters.from_dict([zone], half.to_dict(), fps=10.0)
    rest = [[(c.track_id, c.event.value, c.dwell_s) for c in again.update(
        [(t, feet(*p)) for t, p in frame.items() if p is not None], set(frame))] for frame in frames[3:]]
    assert rest == got[3:]


def test_the_center_anchor_counts_the_box_centre() -> None:
    centre = CounterSpec("mid", CounterKind.LINE, LINE.points, anchor=Anchor.CENTER)
    counters = StreamCounters([LINE, centre])
    # feet cross y = 100 between the frames; the centre (30 px higher) does not
    assert run(counters, [{1: (100, 95)}, {1: (100, 125)}]) == [[], [("door", 1, "entered")]]
    assert run(counters, [{1: (100, 140)}]) == [[("mid", 1, "entered")]]


def test_counts_go_on_across_a_snapshot() -> None:
    frames: list[dict[int, tuple[float, float] | None]] = [
        {1: (20.0 + 10 * i, 40.0 + 9 * i), 2: (180.0 - 5 * i, 160.0 - 7 * i)} for i in range(20)]
    specs = [LINE, CounterSpec("box", CounterKind.ZONE, ((60, 60), (140, 60), (140, 140), (60, 140)))]
    whole = StreamCounters(specs)
    expected = run(whole, frames)
    first = StreamCounters(specs)
    got = run(first, frames[:9])
    restored = StreamCounters.from_dict(specs, first.to_dict())
    got += run(restored, frames[9:])
    assert got == expected
    assert restored.totals() == whole.totals()
    assert sum(len(f) for f in expected) >= 4, "the run crossed nothing: the test would be void"


def test_forget_tracks_keeps_the_totals() -> None:
    counters = StreamCounters([LINE])
    run(counters, [{1: (100, 50)}, {1: (100, 150)}])
    counters.forget_tracks()
    assert counters.totals()[0].entered == 1
    assert run(counters, [{2: (100, 50)}]) == [[]]  # a new track is not matched against the old sides
    assert counters.to_dict()["counters"][0]["sides"] == [[2, -1, 100.0, 50.0]]


@pytest.mark.parametrize(("spec", "message"), [
    (dict(name="a b", kind="line", points=((0, 0), (1, 1))), "counter name 'a b'"),
    (dict(name="", kind="line", points=((0, 0), (1, 1))), "counter name ''"),
    (dict(name="x" * 65, kind="line", points=((0, 0), (1, 1))), "expected 1-64"),
    (dict(name="a", kind="circle", points=((0, 0), (1, 1))), "kind 'circle', expected 'line' or 'zone'"),
    (dict(name="a", kind="line", points=((0, 0), (1, 1), (2, 0))), "line 'a': expected 2 points"),
    (dict(name="a", kind="line", points=((3, 4), (3, 4))), "its two points are the same"),
    (dict(name="a", kind="zone", points=((0, 0), (1, 1))), "zone 'a': expected 3 to 64 points, got 2"),
    (dict(name="a", kind="zone", points=tuple((i, i) for i in range(65))), "expected 3 to 64 points, got 65"),
    (dict(name="a", kind="zone", points=((0, 0), (1, 1), (2, 2))), "enclose no area"),
    (dict(name="a", kind="line", points=((0, 0), (float("nan"), 1))), "expected finite numbers within"),
    (dict(name="a", kind="line", points=((0, 0), (1e9, 1))), "expected finite numbers within"),
    (dict(name="a", kind="line", points=((0, 0), (1,))), "a point must be [x, y]"),
    (dict(name="a", kind="line", points=((0, 0), ("1", 2))), "a point must be two numbers"),
    (dict(name="a", kind="line", points=((0, 0), (1, 1)), margin=-1), "margin -1"),
    (dict(name="a", kind="line", points=((0, 0), (1, 1)), anchor="head"), "anchor 'head'"),
])
def test_bad_counters_are_refused_saying_why(spec: dict, message: str) -> None:
    with pytest.raises(ValueError) as caught:
        CounterSpec(**spec)
    assert message in str(caught.value)


def test_names_are_unique_and_counters_few() -> None:
    with pytest.raises(ValueError, match=r"unique in a stream: \['door'\]"):
        StreamCounters([LINE, LINE])
    with pytest.raises(ValueError, match="at most 16 counters a stream, got 17"):
        StreamCounters([CounterSpec(f"l{i}", CounterKind.LINE, LINE.points) for i in range(17)])


def test_a_spec_reads_back_from_its_dict() -> None:
    zone = CounterSpec("z", CounterKind.ZONE, ((0, 0), (4, 0), (0, 3)), anchor=Anchor.CENTER, margin=0.5)
    assert CounterSpec.from_dict(zone.to_dict()) == zone
    with pytest.raises(ValueError, match=r"unknown fields \['colour'\]"):
        CounterSpec.from_dict({**zone.to_dict(), "colour": "red"})
