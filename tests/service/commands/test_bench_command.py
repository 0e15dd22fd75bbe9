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
    assert service["input_size_auto"] is False  # --light-input fixes it, as GSDT_INPUT_SIZE would
    for variant, res in service["variants"].items():
        track = service["inprocess_track"][variant]
        assert (track["frames"], track["warmup"]) == (3, 2) and track["fps"] > 0 and track["cpu_ms_per_frame"] > 0
        assert res["warmup_frames"] == 2
        # in-process rounds before the first concurrency and after each: every run is held to those around it
        rounds = res["inprocess_round_fps"]
        assert len(rounds) == 3 and rounds == track["round_fps"] and min(rounds) > 0
        runs = {(r["transport"], r["streams"]): r for r in res["runs"]}
        assert set(runs) == {(t, n) for t in ("rest", "rest-w2", "ws", "ws-w2") for n in (1, 2)}
        for (transport, streams), r in runs.items():
            assert r["errors"] == 0, r
            assert r["frames"] == 3 * streams  # the warm-up frames are not counted
            assert r["server_cpu_ms"] > 0 and r["client_cpu_ms"] > 0
            around = rounds[0:2] if streams == 1 else rounds[1:3]
            assert r["inprocess_fps"] == pytest.approx(sum(around) / 2)
            ratio = res["vs_inprocess_track"][f"{transport}x{streams}"]
            assert ratio == pytest.approx(r["throughput_fps"] / r["inprocess_fps"])
    assert "in-process, as gsdt track runs a stream" not in out.out  # --json: one object, no tables


def test_one_stream_rounds_merge_into_their_median() -> None:
    from service.bench import LoadResult, merge_rounds

    def run(fps: float, frames: int, step: float) -> LoadResult:
        return LoadResult("ws", 1, frames, fps, fps, fps, 40.0, 50.0, 60.0, 500.0, 1.0, step, 2.0, 0)

    merged = merge_rounds([run(30.0, 12, 30.0), run(10.0, 12, 90.0), run(28.0, 12, 33.0)])  # one round spoilt
    assert merged.throughput_fps == 28.0 and merged.round_fps == [30.0, 10.0, 28.0]
    assert merged.frames == 36 and merged.server_step_ms == pytest.approx(51.0)
    assert (merged.per_stream_fps_min, merged.per_stream_fps_max) == (10.0, 30.0)
    with pytest.raises(ValueError, match="no rounds"):
        merge_rounds([])


def test_transports_name_their_window() -> None:
    from service.bench import parse_transport

    assert [parse_transport(t) for t in ("rest", "ws", "ws-w1", "ws-w2", "ws-w16", "rest-w2")] == [
        ("rest", 1), ("ws", 1), ("ws", 1), ("ws", 2), ("ws", 16), ("rest", 2)]
    for bad in ("ws-w0", "ws-w", "ws-wx", "rest-w0", "rest-2", "http"):
        with pytest.raises(ValueError, match="expected rest, ws, rest-wN or ws-wN"):
            parse_transport(bad)


def test_bench_refuses_an_unknown_transport_before_measuring(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["bench", "--json", "--quick", "--configs", "light", "--transports", "rest,ws-w0"])
    out = capsys.readouterr()
    assert code != 0 and out.out == ""
    assert "unknown transport 'ws-w0'; expected rest, ws, rest-wN or ws-wN" in out.err
