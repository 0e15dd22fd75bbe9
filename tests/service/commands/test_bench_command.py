"""``gsdt bench`` end to end with its service part: a real server subprocess, REST and WebSocket streams that
send their untimed warm-up frames first, and the in-process ``gsdt track`` figure of the same frames beside
them."""

from __future__ import annotations

import json

import pytest

from service.cli import main


def test_bench_service_part_warms_each_stream_up_and_compares_with_inprocess_track(
        capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["bench", "--json", "--quick", "--configs", "light", "--light-input", "128x96", "--variants", "fp32",
                 "--frames", "1", "--peak-seconds", "0.2", "--streams", "1,2", "--service-frames", "3",
                 "--service-warmup", "2"])
    out = capsys.readouterr()
    assert code == 0, out.err
    service = json.loads(out.out)["service"]
    assert service["warmup_frames"] == 2 and set(service["variants"]) == {"fp32-eager", "fp32"}
    for variant, res in service["variants"].items():
        track = service["inprocess_track"][variant]
        assert (track["frames"], track["warmup"]) == (3, 2) and track["fps"] > 0
        assert res["warmup_frames"] == 2
        runs = {(r["transport"], r["streams"]): r for r in res["runs"]}
        assert set(runs) == {("rest", 1), ("ws", 1), ("rest", 2), ("ws", 2)}
        for (transport, streams), r in runs.items():
            assert r["errors"] == 0, r
            assert r["frames"] == 3 * streams  # the warm-up frames are not counted
            ratio = res["vs_inprocess_track"][f"{transport}x{streams}"]
            assert ratio == pytest.approx(r["throughput_fps"] / track["fps"])
    assert "in-process, as gsdt track runs a stream" not in out.out  # --json: one object, no tables
