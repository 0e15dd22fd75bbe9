"""``service.bench.ServicePlan``: the service part's options resolved and checked before anything is timed (the
part itself runs end to end in ``tests/service/commands/test_bench_command.py``)."""

from __future__ import annotations

import pytest

from service.bench import ONE_STREAM_ROUNDS, ServicePlan


def test_a_full_and_a_quick_service_plan() -> None:
    full, quick = ServicePlan.create(), ServicePlan.create(quick=True)
    assert (full.streams, full.transports, full.warmup, full.min_frames, full.one_stream_rounds) == (
        (1, 4, 16), ("rest", "rest-w2", "ws", "ws-w2"), 8, 36, ONE_STREAM_ROUNDS)
    assert (quick.streams, quick.warmup, quick.min_frames, quick.one_stream_rounds) == ((1, 4), 2, 0, 1)
    given = ServicePlan.create(quick=True, streams=[2], transports=["ws-w4"], warmup=0, frames_per_stream=5)
    assert (given.streams, given.transports, given.warmup, given.frames_per_stream) == ((2,), ("ws-w4",), 0, 5)


@pytest.mark.parametrize(("options", "message"), [
    ({"transports": ("rest", "ws-w0")}, "unknown transport 'ws-w0'; expected rest, ws, rest-wN or ws-wN"),
    ({"frames_per_stream": 0}, "--service-frames must be at least 1 and --service-warmup at least 0, got 0 and 8"),
    ({"warmup": -1}, "got 4 and -1"),
])
def test_a_bad_service_option_is_refused(options: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ServicePlan(**options)
