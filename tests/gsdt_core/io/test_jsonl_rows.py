"""``gsdt_core.io.jsonl``: a line per frame, empty frames included, rounded as the MOT rows; bad input refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gsdt_core.io.jsonl import JsonlResultWriter, frame_record


def test_a_line_per_frame_empty_ones_too(tmp_path: Path) -> None:
    path = tmp_path / "out" / "r.jsonl"
    with JsonlResultWriter(path) as writer:
        writer.write_record(frame_record(1, [3, 5], [(1.004, 2.0, 30.126, 90.0), (40, 50, 60, 70)],
                                         [0.912345, 0.5], ["tracked"] * 2))
        writer.write_record(frame_record(2, [], [], [], []))
        assert writer.frames_written == 2
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert lines == [
        {"frame_index": 1, "tracks": [
            {"track_id": 3, "box": [1.0, 2.0, 30.13, 90.0], "score": 0.9123, "state": "tracked"},
            {"track_id": 5, "box": [40.0, 50.0, 60.0, 70.0], "score": 0.5, "state": "tracked"}]},
        {"frame_index": 2, "tracks": []},
    ]


def test_lengths_that_differ_and_a_closed_writer_are_refused(tmp_path: Path) -> None:
    writer = JsonlResultWriter(tmp_path / "r.jsonl")
    with pytest.raises(ValueError, match="one length, got 2, 1, 1 and 1"):
        frame_record(1, [1, 2], [(0, 0, 1, 1)], [0.5], ["tracked"])
    writer.close()
    writer.close()
    with pytest.raises(ValueError, match="already closed"):
        writer.write_record(frame_record(1, [], [], [], []))
