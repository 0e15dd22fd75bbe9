"""bf16 tracks match fp32 tracks on real frames, the optimised engine tracks as the eager reference, and ``gsdt bench
--json`` prints the figures it promises (the fast path's own tests: tests/gsdt_core/fastpath/)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from gsdt_core.bench import detecting_model
from gsdt_core.config import light_config
from gsdt_core.models.factory import build_model
from gsdt_core.pipeline import Engine, FrameResult, StreamOptions
from gsdt_core.precision import cpu_has_fast_bf16, resolve_precision
from gsdt_core.quantization import default_calibration_path, int8_supported
from gsdt_core.weights import DEFAULT_WEIGHTS

# bf16 on a CPU needs oneDNN's bf16 convolutions: an AVX2-only CPU (AMD Zen 3, say) has none, and refuses it
needs_bf16 = pytest.mark.skipif(not cpu_has_fast_bf16(), reason="this CPU has no oneDNN bf16 convolutions "
                                "(AVX-512 BW/VL/DQ, AMX or AVX-NE-CONVERT): bf16 is refused here")

SAMPLE = Path(__file__).resolve().parents[2] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179" / "img1"


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    files = sorted(SAMPLE.glob("*.jpg"))
    assert len(files) >= 10
    return [cv2.imread(str(p)) for p in files[:10]]


def test_auto_precision_falls_back_to_fp32_without_fast_bf16(monkeypatch: pytest.MonkeyPatch) -> None:
    import gsdt_core.precision as precision

    monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: False)
    assert precision.resolve_precision("auto", torch.device("cpu")).name == "fp32"
    monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: True)
    assert precision.resolve_precision("auto", torch.device("cpu")).name == "bf16"


@pytest.mark.skipif(cpu_has_fast_bf16(), reason="checks the refusal on a CPU without oneDNN bf16")
def test_bf16_on_a_cpu_without_it_is_refused_with_the_reason() -> None:
    """Asked for explicitly, bf16 fails when the engine is made, saying why and what to use, not in the first
    convolution with oneDNN's message; ``auto`` does not choose it."""
    with pytest.raises(ValueError, match=r"bf16 is not available on this CPU: .*AVX-512.*; use auto, fp32 or int8"):
        resolve_precision("bf16", torch.device("cpu"))
    cfg = light_config().replace(input_width=160, input_height=128, name="t-light")
    with pytest.raises(ValueError, match="bf16 is not available on this CPU"):
        Engine(build_model(cfg), precision="bf16", mixed=True)
    assert Engine(build_model(cfg), precision="auto", mixed=True).precision_mode == "fp32"


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file() or not int8_supported(),
                    reason="needs the bundled weights and oneDNN's quantized engine")
def test_auto_runs_int8_where_the_weights_have_their_calibration(tmp_path: Path) -> None:
    """``auto`` on a CPU: int8 with the bundled weights (their artefact lies beside them); the same weights
    copied without it, or with an artefact made for other weights, run the float path (with a warning for the
    latter), where ``int8`` itself refuses."""
    import shutil

    from gsdt_core.quantization import CalibrationError

    assert Engine.load(None, precision="auto").precision_mode == "int8"
    alone = tmp_path / "alone.pt"
    shutil.copyfile(DEFAULT_WEIGHTS, alone)
    float_mode = "bf16-mixed" if cpu_has_fast_bf16() else "fp32"
    assert Engine.load(alone, precision="auto", mixed=True).precision_mode == float_mode
    other = Engine.from_config(light_config(), precision="fp32")  # a random network: other backbone weights
    with pytest.warns(UserWarning, match="precision auto: int8 passed over .*other weights"):
        engine = Engine(other.model, precision="auto", mixed=True,
                        calibration=default_calibration_path(DEFAULT_WEIGHTS))
    assert engine.precision_mode == float_mode
    with pytest.raises(CalibrationError):
        Engine(other.model, precision="int8", calibration=default_calibration_path(DEFAULT_WEIGHTS))


def _tracks(results: list[FrameResult]) -> list[list[tuple[int, str, tuple[float, ...], float]]]:
    return [[(t.track_id, t.state, t.box, t.score) for t in r.tracks] for r in results]


def _engine_pair() -> tuple[Engine, Engine, StreamOptions]:
    """fp32 and bf16 engines on one network: the bundled model when it exists, else a detecting random init.
    With the bundled model the bf16 engine is the one the service runs where it does not run int8 (``auto``
    without a calibration: bf16-mixed), both at the service's input size ``auto``."""
    if DEFAULT_WEIGHTS.is_file():
        fp32 = Engine.load(None, precision="fp32", auto_input_size=True)
        bf16 = Engine(fp32.model, precision="bf16", mixed=True, auto_input_size=True)
        return fp32, bf16, StreamOptions(fps=25.0)
    cfg = light_config().replace(input_width=320, input_height=256, name="t-light")
    # Random features give many near-equal peaks; the threshold goes in the widest gap of the first 16 peaks.
    model = detecting_model(cfg, seed=0, target_detections=8, min_detections=1)
    return Engine(model, precision="fp32"), Engine(model, precision="bf16"), StreamOptions(fps=25.0)


def assert_same_tracks(a: list[list[tuple]], b: list[list[tuple]], box_tol: float, score_tol: float,
                       det_thresh: float = 0.0, margin: float = 0.0) -> None:
    """Per frame the same tracks: each track of one run has one of the other with the same state, its box within
    ``box_tol`` pixels and score within ``score_tol``, except tracks scoring within ``margin`` of the detection
    threshold (a detection that close to it may fall on either side under another precision). The ids may be
    other labels, but one fixed one-to-one map between the two runs' ids holds over all frames."""
    id_map: dict[int, int] = {}
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        unused = list(y)
        for tid, state, box, score in x:
            near = [t for t in unused
                    if t[1] == state and max(abs(p - q) for p, q in zip(t[2], box, strict=True)) <= box_tol]
            if not near:
                assert score < det_thresh + margin, \
                    f"frame {i + 1}: track {tid} {state} {box} ({score:.3f}) has no counterpart in {unused}"
                continue
            other = min(near, key=lambda t: max(abs(p - q) for p, q in zip(t[2], box, strict=True)))
            unused.remove(other)
            assert abs(other[3] - score) <= score_tol, f"frame {i + 1}: score {score} vs {other[3]}"
            assert id_map.setdefault(tid, other[0]) == other[0], f"frame {i + 1}: track {tid} changed identity"
        for tid, _state, box, score in unused:
            assert score < det_thresh + margin, f"frame {i + 1}: extra track {tid} {box} ({score:.3f})"
    assert len(set(id_map.values())) == len(id_map), "two tracks of one run map onto one of the other"


def track_agreement(a: list[list[tuple]], b: list[list[tuple]], box_tol: float) -> tuple[float, float]:
    """How far two runs give the same tracks: (the fraction of track boxes, over all frames and both runs,
    that have a counterpart in the other run within ``box_tol`` pixels, the fraction of matched pairs whose
    ids follow the one-to-one id map that the matches vote for)."""
    pairs: list[tuple[int, int]] = []
    total = matched = 0
    for x, y in zip(a, b, strict=True):
        unused = list(y)
        for tid, _state, box, _score in x:
            near = [t for t in unused if max(abs(p - q) for p, q in zip(t[2], box, strict=True)) <= box_tol]
            if near:
                other = min(near, key=lambda t: max(abs(p - q) for p, q in zip(t[2], box, strict=True)))
                unused.remove(other)
                pairs.append((tid, other[0]))
        total += len(x) + len(y)
        matched += 2 * (len(y) - len(unused))
    if not pairs:
        return (1.0 if total == 0 else 0.0), 1.0
    votes: dict[tuple[int, int], int] = {}
    for p in pairs:
        votes[p] = votes.get(p, 0) + 1
    used_a: set[int] = set()
    used_b: set[int] = set()
    agreeing = 0
    for (ia, ib), n in sorted(votes.items(), key=lambda kv: -kv[1]):
        if ia not in used_a and ib not in used_b:
            used_a.add(ia)
            used_b.add(ib)
            agreeing += n
    return matched / total, agreeing / len(pairs)


def _write_mot(results: list[list[tuple]], path: Path) -> Path:
    from gsdt_core.io.mot import format_mot_row

    rows = [format_mot_row(i + 1, tid, (x1, y1, x2 - x1, y2 - y1), score)
            for i, tracks in enumerate(results) for tid, _state, (x1, y1, x2, y2), score in tracks]
    path.write_text("\n".join(rows) + "\n")
    return path


@needs_bf16
def test_bf16_and_fp32_paths_give_the_same_tracks_on_real_frames(tmp_path: Path) -> None:
    frames = [cv2.imread(str(p)) for p in sorted(SAMPLE.glob("*.jpg"))]  # the whole 39-frame clip
    fp32, bf16, options = _engine_pair()
    assert bf16.precision.name == "bf16" and fp32.precision.name == "fp32"
    s32, s16 = fp32.new_stream(options), bf16.new_stream(options)
    a = _tracks([fp32.step(s32, f) for f in frames])
    b = _tracks([bf16.step(s16, f) for f in frames])
    assert sum(len(x) for x in a) >= len(frames), "the fp32 run tracked (almost) nothing: the test would be void"
    # A flat heatmap peak may move by one feature-map cell under bf16: that is the box tolerance (original
    # pixels). The bundled model's scores sit close to its threshold, so a detection within bf16's error of it
    # may fall on either side and start or end a track a frame apart, and an id switch may fall in one run and
    # not the other: most boxes and most ids agree. Measured on AMD Zen 4/5 (AVX-512 bf16) at input size auto
    # (640x480 from frame 5-7): gsdt-light-v5 94% of boxes, 86% of ids (fp32 switches one person's id twice
    # where bf16 keeps it, bf16 another's once where fp32 keeps it: 4 and 1 id switches against the ground
    # truth); v4 81% / 92% (at a fixed 768x576 only 69% / 77%, where the clip's large people stood above the
    # heights v4 was trained on and its scores there were marginal: the model card's Input size).
    h, w = frames[0].shape[:2]
    input_w, input_h = fp32.input_size_of(s32)
    cell = fp32.config.down_ratio / min(input_w / w, input_h / h)
    boxes, ids = track_agreement(a, b, box_tol=cell + 1.0)
    assert boxes >= 0.75 and ids >= 0.8, f"bf16 vs fp32: {boxes:.0%} of boxes matched, {ids:.0%} ids agree"
    if DEFAULT_WEIGHTS.is_file():
        # ... and the bf16 tracks are about as good against the ground truth. Measured with gsdt-light-v4 (fp32
        # vs bf16-mixed): HOTA 66.0 vs 66.9, MOTA 80.3 vs 81.2, IDF1 85.6 vs 89.3 (scores at the threshold fall
        # on either side: the model card's precision table). HOTA holds within 1.5; MOTA and IDF1 may not fall
        # further than that.
        from gsdt_core.evaluation import evaluate

        gt = SAMPLE.parent / "gt" / "gt.txt"
        r32 = evaluate(gt, _write_mot(a, tmp_path / "fp32.txt")).combined
        r16 = evaluate(gt, _write_mot(b, tmp_path / "bf16.txt")).combined
        for metric, drop in (("HOTA", 1.5), ("MOTA", 10.0), ("IDF1", 5.0)):
            assert r16[metric] >= r32[metric] - drop, f"{metric}: bf16 {r16[metric]:.2f} vs fp32 {r32[metric]:.2f}"


def test_optimised_fp32_engine_tracks_as_the_eager_reference(frames: list[np.ndarray]) -> None:
    cfg = light_config().replace(input_width=320, input_height=256, name="t-light")
    model = detecting_model(cfg, seed=0, target_detections=8)
    ref, fast = Engine(model, precision="fp32", optimize=False), Engine(model, precision="fp32")
    sr, sf = ref.new_stream(), fast.new_stream()
    a = _tracks([ref.step(sr, f) for f in frames[:6]])
    b = _tracks([fast.step(sf, f) for f in frames[:6]])
    assert sum(len(x) for x in a) > 0
    assert_same_tracks(a, b, box_tol=1e-2, score_tol=1e-4)
    assert "graph_gnn" in fast.step(sf, frames[6]).timings_ms


@needs_bf16
def test_mixed_keeps_heads_and_neck_in_fp32(frames: list[np.ndarray]) -> None:
    cfg = light_config().replace(input_width=160, input_height=128, name="t-light")
    engine = Engine(build_model(cfg), precision="bf16", mixed=True)
    net = engine.network()
    assert net.heads[0].hm_first.weight.dtype == net.heads[0].w_rest.dtype == torch.float32
    assert net.backbone.smooth[0].block[0].weight.dtype == torch.float32
    assert net.backbone.features[3].conv[0].weight.dtype == torch.bfloat16
    result = engine.step(engine.new_stream(), frames[0])
    assert result.frame_index == 1


def test_warmup_builds_the_fast_copy_and_leaves_no_stream_behind(frames: list[np.ndarray]) -> None:
    cfg = light_config().replace(input_width=160, input_height=128, name="t-light")
    engine = Engine(build_model(cfg), precision="auto")
    seconds = engine.warmup(batch_sizes=(1, 2), frames=1)
    assert seconds > 0 and engine.network() is engine.network() and engine.network() is not engine.model
    engine.refresh()
    assert engine._net is None


def test_bench_json_quick_prints_the_required_keys(capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main

    code = main(["bench", "--json", "--quick", "--skip-service", "--frames", "1", "--paper-frames", "1",
                 "--light-input", "128x96", "--paper-input", "128x96", "--peak-seconds", "0.2"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["peak_gflops"] > 0
    assert set(report["configs"]) == {"paper", "light"}
    for name, entry in report["configs"].items():
        assert entry["input"] == [128, 96]
        for key in ("model_fps", "gflop_per_frame", "fraction_of_peak"):
            assert isinstance(entry[key], float) and entry[key] > 0, (name, key)
        assert {"image_decode", "letterbox", "backbone", "graph_gnn", "heads_decode", "association"} \
            <= set(entry["stage_ms"])
        # int8 beside the baseline on the light model (bundled weights and their calibration), skipped on paper;
        # bf16 where this CPU runs it, else skipped with the reason
        bf16 = {"bf16"} if cpu_has_fast_bf16() else set()
        expected = {"fp32-eager", "fp32", "auto"} | bf16 | ({"int8"} if name == "light" else set())
        assert set(entry["variants"]) == expected, name
        assert set(entry["skipped_variants"]) == {"bf16", "int8"} - expected
        assert set(entry["skipped_reasons"]) == set(entry["skipped_variants"])
        assert all(isinstance(r, str) and r for r in entry["skipped_reasons"].values())
        assert entry["baseline"]["variant"] == "fp32-eager"
        # the fast path's FLOPs are its own (three heads at the peaks only), not the eager reference's
        assert entry["variants"]["auto"]["gflop_per_frame"] < entry["baseline"]["gflop_per_frame"]
    # auto as the service runs it: int8 on the light model (its artefact is bundled), the float path on paper
    assert report["configs"]["light"]["variants"]["auto"]["variant"] == "auto(int8)"
    assert report["peak_dtype"] == ("bf16" if cpu_has_fast_bf16() else "fp32")


def test_bench_batches_streams_and_gives_frames_per_stream(capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main

    code = main(["bench", "--json", "--skip-service", "--configs", "light", "--light-input", "128x96",
                 "--variants", "auto", "--frames", "1", "--batch", "3", "--peak-seconds", "0.2"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["batch"] == 3 and report["device"] == "cpu"
    for res in report["configs"]["light"]["variants"].values():
        assert res["batch"] == 3
        assert res["extra"]["fps_per_stream"] == pytest.approx(res["model_fps"] / 3)


def test_bench_interleaves_the_variants_in_rounds_and_reports_the_median(capsys: pytest.CaptureFixture[str]) -> None:
    """Each variant's frames split over the rounds the variants take turns in; its figure the median round."""
    from service.cli import main

    code = main(["bench", "--json", "--skip-service", "--configs", "light", "--light-input", "128x96",
                 "--variants", "fp32,auto", "--frames", "5", "--rounds", "3", "--peak-seconds", "0.2"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    variants = report["configs"]["light"]["variants"]
    assert set(variants) == {"fp32-eager", "fp32", "auto"}
    for res in variants.values():
        rounds = res["round_fps"]
        assert len(rounds) == 3 and all(f > 0 for f in rounds)
        assert res["frames"] == 5
        assert res["model_fps"] == pytest.approx(sorted(rounds)[1])  # the median round (its total, per frame)
        assert res["ms_per_frame"] == pytest.approx(1000.0 / res["model_fps"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_bench_on_a_missing_gpu_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main

    assert main(["bench", "--device", "cuda", "--skip-service"]) == 2
    assert "sees no CUDA device" in capsys.readouterr().err


def test_flops_of_sparse_heads_are_the_dense_ones_less_the_cells_not_read() -> None:
    from gsdt_core.flops import count_flops

    cfg = light_config().replace(input_width=128, input_height=96, num_gnn_layers=2, name="t-light")
    model = build_model(cfg).eval()
    dense = count_flops(model, 128, 96, num_tracklets=3)
    sparse = count_flops(model, 128, 96, num_tracklets=3, sparse_heads_k=50)
    heads = model.heads[2]
    per_cell = sum(getattr(heads, n)[0].weight.numel() + getattr(heads, n)[2].weight.numel()
                   for n in ("wh", "reg", "id"))
    assert dense - sparse == 2 * per_cell * (32 * 24 - 50)


def test_precision_modes_parse_to_engine_arguments() -> None:
    from gsdt_core.precision import parse_precision_mode

    assert parse_precision_mode("auto") == ("auto", True)
    assert parse_precision_mode("fp32") == ("fp32", False)
    assert parse_precision_mode("bf16") == ("bf16", False)
    assert parse_precision_mode(" BF16-mixed") == ("bf16", True)
    assert parse_precision_mode("fp16-mixed") == ("fp16", True)
    with pytest.raises(ValueError, match="expected one of auto, fp32"):
        parse_precision_mode("bf16-fast")


def test_track_fps_times_a_running_stream_at_the_size_it_chose() -> None:
    """``track_fps`` (the in-process figure the service is held to) times only the frames after the warm-up, at
    the stream's own input size: on the bundled clip's near people an ``auto`` stream has moved to 640x480."""
    from gsdt_core.bench import sample_jpegs, track_fps

    engine = Engine.load(None, precision="auto", auto_input_size=True)
    jpegs = sample_jpegs()
    run = track_fps(engine, jpegs, frames=3, warmup=10)
    assert (run.frames, run.warmup) == (3, 10) and run.fps > 0
    assert run.input_size in ([640, 480], [512, 384]), run
    fixed = track_fps(Engine.load(None, precision="auto"), jpegs, frames=2, warmup=0)
    assert fixed.input_size == [768, 576]
    with pytest.raises(ValueError, match="frames >= 1"):
        track_fps(engine, jpegs, frames=0)
