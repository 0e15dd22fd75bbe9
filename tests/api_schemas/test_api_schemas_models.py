"""The wire models: validation with clear messages, JSON and msgpack round trips, no heavy imports."""

from __future__ import annotations

import re
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from pydantic import BaseModel, ValidationError

from api_schemas import (
    CounterIn,
    ErrorBody,
    FrameEnvelope,
    FrameResponse,
    MsgpackDecodeError,
    SessionOptions,
    SessionUpdate,
    StreamError,
    TrackOut,
    pack,
    to_msgpack,
    unpack,
)


def test_envelope_needs_exactly_one_payload_and_a_matching_shape() -> None:
    assert FrameEnvelope(image=b"\xff\xd8\xff").image == b"\xff\xd8\xff"
    ok = FrameEnvelope(array=bytes(2 * 3 * 4), shape=[2, 3, 4], frame_index=5, timestamp=1.5)
    assert ok.frame_index == 5 and ok.channel_order.value == "bgr"
    cases = {
        "exactly one of 'image'": {},
        "exactly one of": {"image": b"x", "array": b"x", "shape": [1, 1]},
        "needs 'shape'": {"array": b"xx"},
        "needs 4": {"array": b"xx", "shape": [2, 2]},
        "1, 3 or 4 channels": {"array": bytes(8), "shape": [2, 2, 2]},
        "dtype 'uint8'": {"array": bytes(4), "shape": [2, 2], "dtype": "float32"},
        "positive": {"array": b"", "shape": [0, 2]},
        "greater than or equal to 1": {"image": b"x", "frame_index": 0},
        "Extra inputs": {"image": b"x", "extra": 1},
    }
    for message, data in cases.items():
        with pytest.raises(ValidationError, match=message):
            FrameEnvelope.model_validate(data)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_numbers_are_refused_as_such(value: float) -> None:
    """NaN fails every bound (a NaN fps read 'less than or equal to 240'); each input model says what it is."""
    cases: list[tuple[type[BaseModel], dict[str, Any], str]] = [
        (FrameEnvelope, {"image": b"x", "timestamp": value}, "timestamp"),
        (SessionOptions, {"fps": value}, "fps"),
        (SessionOptions, {"det_thresh": value}, "det_thresh"),
        (SessionUpdate, {"iou_thresh": value}, "iou_thresh"),
        (CounterIn, {"name": "a", "kind": "line", "points": [[value, 0], [1, 1]]}, "points.0.0"),
        (CounterIn, {"name": "a", "kind": "line", "points": [[0, 0], [1, 1]], "margin": value}, "margin"),
    ]
    for model, data, field in cases:
        with pytest.raises(ValidationError, match=rf"{re.escape(field)}\n  Input should be a finite number"):
            model.model_validate(data)


def test_numbers_booleans_and_strings_are_not_taken_for_one_another() -> None:
    """The input models take JSON's (and msgpack's) types as the schema gives them: pydantic's lax mode read
    ``{"fps": true}`` as fps 1, ``{"frame_index": true}`` as frame 1 and ``{"camera_motion": "yes"}`` as on."""
    cases: list[tuple[type[BaseModel], dict[str, Any], str, str]] = [
        (SessionOptions, {"fps": True}, "fps", "a valid number"),
        (SessionOptions, {"fps": "25"}, "fps", "a valid number"),
        (SessionOptions, {"layer": True}, "layer", "a valid integer"),
        (SessionOptions, {"input_size": [True, 384]}, "input_size.tuple[int, int].0", "a valid integer"),
        (SessionOptions, {"camera_motion": "yes"}, "camera_motion", "a valid boolean"),
        (SessionOptions, {"camera_motion": 1}, "camera_motion", "a valid boolean"),
        (SessionUpdate, {"det_thresh": True}, "det_thresh", "a valid number"),
        (SessionUpdate, {"max_lost_seconds": "3"}, "max_lost_seconds", "a valid number"),
        (CounterIn, {"name": "a", "kind": "line", "points": [[0, True], [1, 1]]}, "points.0.1", "a valid number"),
        (CounterIn, {"name": "a", "kind": "line", "points": [[0, 0], [1, 1]], "margin": False}, "margin",
         "a valid number"),
        (FrameEnvelope, {"image": b"x", "frame_index": True}, "frame_index", "a valid integer"),
        (FrameEnvelope, {"image": b"x", "timestamp": "1.5"}, "timestamp", "a valid number"),
        (FrameEnvelope, {"array": bytes(4), "shape": [2, True]}, "shape.1", "a valid integer"),
    ]
    for model, data, field, expected in cases:
        with pytest.raises(ValidationError, match=rf"{re.escape(field)}\n  Input should be {expected}"):
            model.model_validate(data)
    # an int is a number: JSON does not tell 25 from 25.0
    assert SessionOptions.model_validate({"fps": 25, "det_thresh": 0.3, "input_size": [512, 384]}).fps == 25.0
    assert CounterIn.model_validate({"name": "a", "kind": "line", "points": [[0, 0], [1, 1]]}).points[1] == (1.0, 1.0)
    assert FrameEnvelope.model_validate({"image": b"x", "timestamp": 3}).timestamp == 3.0
    # an in-process caller's numpy numbers are numbers
    numpy_options = SessionOptions(fps=np.float32(12.5), layer=np.int64(0), input_size=(np.int64(512), np.int32(384)))
    assert (numpy_options.fps, numpy_options.layer, numpy_options.input_size) == (12.5, 0, (512, 384))
    assert type(numpy_options.layer) is int and all(type(v) is int for v in numpy_options.input_size)


def test_session_options_ranges() -> None:
    assert SessionOptions().fps == 30.0 and SessionOptions().layer is None
    for bad in ({"fps": 0}, {"fps": 1000}, {"det_thresh": 0}, {"iou_thresh": 1.5}, {"layer": -1},
                {"max_lost_seconds": 0}):
        with pytest.raises(ValidationError):
            SessionOptions.model_validate(bad)


def test_results_round_trip_through_json_and_msgpack() -> None:
    result = FrameResponse(
        session_id="s",
        frame_index=3,
        tracks=[TrackOut(track_id=7, box=(1.25, 2.5, 30.0, 60.125), score=0.75, state="tracked")],
        timings_ms={"total": 12.5},
        batch_size=2,
        dropped_frames=[2],
        timestamp=9.0,
    )
    assert FrameResponse.model_validate_json(result.model_dump_json()) == result
    assert FrameResponse.model_validate(unpack(to_msgpack(result))) == result
    error = StreamError(error="frame_order", detail="expected 4", expected_frame_index=4)
    assert unpack(to_msgpack(error))["type"] == "error"
    assert ErrorBody.model_validate_json(ErrorBody(error="internal", detail="x").model_dump_json()).detail == "x"


def test_unpack_refuses_bad_msgpack_with_a_reason() -> None:
    assert unpack(pack({"image": b"\x00\x01"})) == {"image": b"\x00\x01"}
    with pytest.raises(MsgpackDecodeError, match="trailing"):
        unpack(pack(1) + pack(2))
    # each says why: msgpack raises the first two without a message
    with pytest.raises(MsgpackDecodeError, match=r"^not valid msgpack: a byte that msgpack never uses"):
        unpack(b"\xc1")
    with pytest.raises(MsgpackDecodeError, match=r"^not valid msgpack: nested too deeply$"):
        unpack(b"\x91" * 5000 + b"\xc0")
    with pytest.raises(MsgpackDecodeError, match=r"^not valid msgpack: Unpack failed: incomplete input$"):
        unpack(pack({"image": bytes(100)})[:20])


def test_api_schemas_imports_only_pydantic_and_msgpack() -> None:
    code = (
        "import sys, api_schemas, api_schemas.codec; "
        "bad = [m for m in ('torch', 'numpy', 'fastapi', 'starlette', 'cv2', 'httpx', 'gsdt_core', 'service') "
        "if m in sys.modules]; print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
