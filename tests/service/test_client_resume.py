"""service.client.track_frames against a live server: a sequence over REST with several requests in flight, in
order, as in process; a frame refused as out of turn while the frame before it is still on its way is sent
again once that one is answered."""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future

import numpy as np
import pytest

from api_schemas import FrameResponse
from gsdt_core.pipeline import Engine
from service.client import ServiceError, TrackingClient, track_frames
from service.client.resume import _in_turn

from service_helpers import LiveServer, assert_same_run, run_in_process


@pytest.mark.parametrize("window", [1, 3])
def test_track_frames_gives_the_in_process_run(
    server: LiveServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray], window: int
) -> None:
    expected = run_in_process(engine, tud_images)
    with TrackingClient(server.url) as client:
        sid = client.create_session().session_id
        got = list(track_frames(client, sid, enumerate(tud_jpegs, start=1), window=window))
    assert [g.frame_index for g in got] == list(range(1, len(tud_jpegs) + 1))
    assert_same_run(got, expected)
    with pytest.raises(ValueError, match="window must be at least 1"):
        next(track_frames(client, sid, [], window=0))


def test_a_frame_out_of_turn_is_sent_again_after_the_one_before(
    server: LiveServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    # Frame 2 goes out while frame 1 is not sent yet (say, in a retry's backoff after a failover): alone, the
    # server refuses it after 0.5 s (409 frame_order, expected 1); it is sent again once frame 1 is answered.
    expected = run_in_process(engine, tud_images[:2])
    with TrackingClient(server.url) as client:
        sid = client.create_session().session_id
        first: Future[FrameResponse] = Future()

        def send_first_late() -> None:
            time.sleep(1.5)
            first.set_result(client.track(sid, tud_jpegs[0], frame_index=1))

        late = threading.Thread(target=send_first_late)
        late.start()
        second = _in_turn(client, sid, tud_jpegs[1], 2, first)
        late.join(60)
        assert_same_run([first.result(), second], expected)
        # without a frame before it to wait for, the refusal is the answer
        with pytest.raises(ServiceError) as refused:
            _in_turn(client, sid, tud_jpegs[3], 4, None)
        assert refused.value.status == 409 and refused.value.body is not None
        assert refused.value.body.expected_frame_index == 3
