"""The counters on real people's trajectories: TUD-Stadtmitte's ground-truth tracks (179 frames, 10 people
walking across a shopping street), each line's crossings against a direct computation from the same boxes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gsdt_core.counting import CounterKind, CounterSpec, StreamCounters

GT = Path(__file__).resolve().parents[2] / "data" / "TUD-Stadtmitte" / "gt" / "gt.txt"


def _tracks() -> dict[int, list[tuple[int, tuple[float, float, float, float]]]]:
    rows = np.loadtxt(GT, delimiter=",")
    frames: dict[int, list[tuple[int, tuple[float, float, float, float]]]] = {}
    for f, i, x, y, w, h in rows[:, :6]:
        frames.setdefault(int(f), []).append((int(i), (x, y, x + w, y + h)))
    return frames


def _expected(frames: dict, x_line: float, margin: float) -> list[tuple[int, int, str]]:
    """Each person's feet x against the vertical line, the side kept while within ``margin`` of it: a crossing
    wherever the side changes. The line runs top to bottom, so its right-hand side is the image's left:
    moving leftwards across it is 'entered'."""
    side: dict[int, int] = {}
    out = []
    for f in sorted(frames):
        for i, (x1, _, x2, _) in frames[f]:
            d = (x1 + x2) / 2 - x_line
            if abs(d) < margin:
                continue
            now = -1 if d > 0 else 1
            if i in side and side[i] != now:
                out.append((f, i, "entered" if now > 0 else "exited"))
            side[i] = now
    return out


@pytest.mark.parametrize("margin", [0.0, 2.0, 10.0])
def test_line_crossings_of_real_trajectories(margin: float) -> None:
    frames = _tracks()
    last_frame = {i: f for f in sorted(frames) for i, _ in frames[f]}
    lines = [160.0, 320.0, 480.0]
    counters = StreamCounters([CounterSpec(f"x{int(x)}", CounterKind.LINE, ((x, -1000.0), (x, 2000.0)),
                                           margin=margin) for x in lines])
    got: dict[str, list[tuple[int, int, str]]] = {f"x{int(x)}": [] for x in lines}
    for f in sorted(frames):
        live = {i for i, last in last_frame.items() if last >= f}
        for c in counters.update(frames[f], live):
            got[c.counter].append((f, c.track_id, c.event.value))
    for x in lines:
        assert got[f"x{int(x)}"] == _expected(frames, x, margin), x
    totals = {t.name: (t.entered, t.exited) for t in counters.totals()}
    assert sum(a + b for a, b in totals.values()) >= 5, f"too few crossings for a test: {totals}"
