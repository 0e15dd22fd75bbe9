"""Frames sent as form uploads (multipart/form-data), as curl -F, requests' and httpx's files= and browsers send a
file, against a live server: the same tracks as plain image bodies, the form's fields, the OpenAPI form."""

from __future__ import annotations

import logging
import random
import shutil
import subprocess
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from api_schemas import FrameResponse
from gsdt_core.pipeline import Engine, StreamOptions
from service.errors import ApiError
from service.forms import FORM_FIELDS, parse_form

from service_helpers import LiveServer, assert_same_run, run_in_process


def form_body(files: dict[str, object], data: dict[str, str] | None = None) -> tuple[bytes, str]:
    """A multipart/form-data body and its Content-Type, encoded by httpx (what its ``files=`` sends)."""
    request = httpx.Request("POST", "http://127.0.0.1/", files=files, data=data)
    return request.read(), request.headers["content-type"]


def test_a_run_uploaded_as_forms_tracks_as_plain_bodies_do(
    server: LiveServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    expected = run_in_process(engine, tud_images[:10], StreamOptions(fps=25))
    with httpx.Client(base_url=server.url) as http:
        sid = http.post("/v1/sessions", json={"fps": 25}).json()["session_id"]
        got = []
        for index, jpeg in enumerate(tud_jpegs[:10], start=1):
            if index % 2:  # requests-style: (filename, bytes, content type), the index and time as form fields
                response = http.post(f"/v1/sessions/{sid}/frames",
                                     files={"file": (f"{index:06d}.jpg", jpeg, "image/jpeg")},
                                     data={"frame_index": str(index), "timestamp": str(index / 25)})
            else:  # bytes alone: no media type given (httpx sends application/octet-stream): told by the bytes
                response = http.post(f"/v1/sessions/{sid}/frames", files={"image": jpeg})
            assert response.status_code == 200, response.text
            result = FrameResponse.model_validate_json(response.content)
            assert result.frame_index == index and result.session_id == sid
            assert result.timestamp == (index / 25 if index % 2 else None)
            got.append(result)
    assert_same_run(got, expected)


def test_a_png_upload_and_curl(server: LiveServer, tud_images: list[np.ndarray], tmp_path: Path) -> None:
    png = cv2.imencode(".png", tud_images[0])[1].tobytes()
    with httpx.Client(base_url=server.url) as http:
        sid = http.post("/v1/sessions").json()["session_id"]
        response = http.post(f"/v1/sessions/{sid}/frames", files={"file": ("f.png", png, "image/png")})
        assert response.status_code == 200, response.text
        assert response.json()["frame_index"] == 1 and response.json()["tracks"]
        curl = shutil.which("curl")
        if curl is None:
            pytest.skip("curl is not installed")
        path = tmp_path / "frame.png"
        path.write_bytes(png)
        out = subprocess.run([curl, "-sS", "-F", f"file=@{path}", "-F", "frame_index=2",
                              f"{server.url}/v1/sessions/{sid}/frames"], capture_output=True, check=True, timeout=60)
        assert FrameResponse.model_validate_json(out.stdout).frame_index == 2


def _bad_forms(jpeg: bytes) -> dict[str, tuple[dict[str, tuple], dict[str, str] | None, int, str, str]]:
    """case -> (files, data, status, error kind, what the detail says); ``(None, value)``: a plain field."""
    image = ("a.jpg", jpeg, "image/jpeg")
    return {
        "a tracker option as a field": ({"file": image}, {"conf": "0.5"}, 400, "invalid_form",
                                        "unexpected form field 'conf'"),
        "a tracker option as a text/plain part": ({"file": image, "det_thresh": (None, b"0.3", "text/plain")}, None,
                                                  400, "invalid_form", "unexpected form field 'det_thresh'"),
        "no file": ({"frame_index": (None, b"1")}, None, 400, "invalid_form", "has 0"),
        "frame_index not ASCII digits": ({"file": image}, {"frame_index": "\u00b2"}, 400, "invalid_form",
                                         "frame_index must be an integer >= 1"),
        "two files": ({"a": image, "b": image}, None, 400, "invalid_form", "has 2"),
        "more parts than a frame has": ({"file": image, "a": (None, b"1"), "b": (None, b"2"), "c": (None, b"3")},
                                        None, 400, "invalid_form", "at most 3 parts"),
        "frame_index 0": ({"file": image}, {"frame_index": "0"}, 400, "invalid_form",
                          "frame_index must be an integer >= 1"),
        "timestamp not a number": ({"file": image}, {"timestamp": "noon"}, 400, "invalid_form",
                                   "timestamp must be a finite number"),
        "a GIF": ({"file": ("a.gif", b"GIF89a", "image/gif")}, None, 415, "unsupported_media_type",
                  "must be a JPEG, PNG or WebP"),
        "not an image": ({"file": ("a.txt", b"hello", "application/octet-stream")}, None, 400, "invalid_image",
                         "not a JPEG, PNG or WebP"),
        "a truncated JPEG": ({"file": ("a.jpg", jpeg[: len(jpeg) // 2], "image/jpeg")}, None, 400,
                             "truncated_image", "truncated"),
    }


@pytest.mark.parametrize("case", list(_bad_forms(b"")))
def test_a_bad_form_is_refused_saying_what_was_wrong(server: LiveServer, tud_jpegs: list[bytes], case: str) -> None:
    files, data, status, kind, says = _bad_forms(tud_jpegs[0])[case]
    body, content_type = form_body(files, data)
    with httpx.Client(base_url=server.url) as http:
        sid = http.post("/v1/sessions").json()["session_id"]
        response = http.post(f"/v1/sessions/{sid}/frames", content=body, headers={"Content-Type": content_type})
        assert response.status_code == status, (case, response.text)
        assert response.json()["error"] == kind and says in response.json()["detail"], (case, response.json())
        assert http.get(f"/v1/sessions/{sid}").json()["frames_processed"] == 0, case
        ok = http.post(f"/v1/sessions/{sid}/frames", files={"file": ("a.jpg", tud_jpegs[0], "image/jpeg")})
        assert ok.status_code == 200 and ok.json()["frame_index"] == 1, case  # the session goes on


def test_forms_that_are_not_well_formed(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    body, content_type = form_body({"file": ("a.jpg", tud_jpegs[0], "image/jpeg")})
    with httpx.Client(base_url=server.url) as http:
        sid = http.post("/v1/sessions").json()["session_id"]
        url = f"/v1/sessions/{sid}/frames"
        for case, content, ctype in [
            ("no boundary", body, "multipart/form-data"),
            ("another boundary", body, "multipart/form-data; boundary=not-the-one"),
            ("cut short", body[: len(body) // 2], content_type),
            ("closing boundary missing", body[: body.rindex(b"--\r\n")], content_type),
        ]:
            response = http.post(url, content=content, headers={"Content-Type": ctype})
            assert response.status_code == 400, (case, response.text)
            assert response.json()["error"] == "invalid_form", (case, response.json())
        mismatch = http.post(url, params={"frame_index": 1}, files={"file": ("a.jpg", tud_jpegs[0], "image/jpeg")},
                             data={"frame_index": "2"})
        assert mismatch.status_code == 400 and "in the query and in the form differ" in mismatch.json()["detail"]
        assert http.get(f"/v1/sessions/{sid}").json()["frames_processed"] == 0


def test_parse_form_reads_what_clients_send(tud_jpegs: list[bytes]) -> None:
    jpeg = tud_jpegs[0]
    body, content_type = form_body({"upload": ("x.jpg", jpeg, "image/jpeg")}, {"frame_index": "7"})
    form = parse_form(body, content_type, 1 << 20)
    assert (form.image, form.media_type, form.frame_index, form.timestamp) == (jpeg, "image/jpeg", 7, None)
    # a quoted boundary, a preamble before the first part, a field without a filename holding the bytes (curl's
    # -F 'file=<frame.jpg'), the boundary parameter after another one
    boundary = "b0undary+with=odd'chars"
    raw = (b"preamble, ignored\r\n--" + boundary.encode() + b"\r\n"
           b'Content-Disposition: form-data; name="file"\r\n\r\n' + jpeg + b"\r\n--" + boundary.encode() + b"--\r\n")
    form = parse_form(raw, f'multipart/form-data; charset=utf-8; boundary="{boundary}"', 1 << 20)
    assert form.image == jpeg and form.media_type == "" and form.frame_index is None
    assert FORM_FIELDS == ("frame_index", "timestamp")


def test_the_openapi_document_offers_the_form(server: LiveServer) -> None:
    spec = httpx.get(f"{server.url}/openapi.json").json()
    content = spec["paths"]["/v1/sessions/{session_id}/frames"]["post"]["requestBody"]["content"]
    form = content["multipart/form-data"]["schema"]
    assert form["required"] == ["file"] and form["properties"]["file"]["format"] == "binary"
    assert set(form["properties"]) == {"file", *FORM_FIELDS}
    assert {"image/jpeg", "image/png", "application/msgpack"} <= set(content)


def test_mutated_forms_are_read_or_refused_and_never_crash(tud_jpegs: list[bytes],
                                                         caplog: pytest.LogCaptureFixture) -> None:
    # 3000 seeded mutations of a real form (bytes changed, cut, inserted, deleted; the boundary parameter
    # mangled): each parses or is an ApiError (400, 413 or 415), never another exception (a 500), and the
    # parser's own warnings stay out of the log (each refusal is answered and counted already).
    body, content_type = form_body({"file": ("a.jpg", tud_jpegs[0][:4000], "image/jpeg")},
                                   {"frame_index": "3", "timestamp": "1.5"})
    rng = random.Random(0)
    outcomes: dict[str, int] = {}
    with caplog.at_level(logging.WARNING):
        for _ in range(3000):
            mutated = bytearray(body)
            op = rng.randrange(4)
            at = rng.randrange(len(mutated))
            if op == 0:
                for _ in range(rng.randint(1, 8)):
                    mutated[rng.randrange(len(mutated))] = rng.randrange(256)
            elif op == 1:
                del mutated[at:]
            elif op == 2:
                mutated[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 40)))
            else:
                del mutated[at:at + rng.randint(1, 200)]
            ctype = content_type if rng.random() > 0.05 else content_type.replace(
                "boundary=", rng.choice(['boundary="', "boundary=;", "charset=x; boundary=", "boundary= "]))
            try:
                parse_form(bytes(mutated), ctype, 1 << 20)
                outcome = "parsed"
            except ApiError as exc:
                assert exc.status_code in (400, 413, 415), exc.body
                outcome = exc.body.error.value
            outcomes[outcome] = outcomes.get(outcome, 0) + 1
    assert set(outcomes) <= {"parsed", "invalid_form"} and outcomes.get("invalid_form", 0) > 500, outcomes
    assert not [r for r in caplog.records if r.name.startswith("python_multipart")]
