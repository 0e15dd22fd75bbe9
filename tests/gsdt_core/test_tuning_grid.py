"""``gsdt tune``'s grid: the names it takes (the tracker's thresholds and the person prior's) and what it refuses."""

from __future__ import annotations

import pytest

from gsdt_core.tuning import parse_grid


def test_the_grid_takes_the_tracker_thresholds_and_the_prior() -> None:
    grid = parse_grid(["det_thresh=0.1,0.2,0.1", "prior_thresh=0,0.1,0.3"])
    assert grid == {"det_thresh": [0.1, 0.2], "prior_thresh": [0.0, 0.1, 0.3]}


@pytest.mark.parametrize(("spec", "message"), [
    (["prior=0.1"], "unknown threshold 'prior'; expected one of det_thresh, .*, prior_thresh"),
    (["prior_thresh=0.1", "prior_thresh=0.2"], "prior_thresh given twice"),
    (["prior_thresh=x"], "expected numbers, got 'x'"),
    (["prior_thresh"], "expected NAME=V1,V2"),
])
def test_a_bad_grid_says_what_was_expected(spec: list[str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_grid(spec)
