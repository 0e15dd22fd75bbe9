"""The inference fast path (gsdt_core.fastpath) computes the reference network's function, bf16 tracks match fp32
tracks on real frames, and ``gsdt bench --json`` prints the figures it promises."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from gsdt_core.bench import detecting_model
from gsdt_core.config import light_config, paper_config
from gsdt_core.decode import decode, top_peaks
from gsdt_core.fastpath import CollapsedGNN, FastDeformConv, FusedHeadSet, build_inference_net, detect, letterbox_into
from gsdt_core.letterbox import letterbox_image, prepare_frame
from gsdt_core.models.deform_conv import ModulatedDeformConv2d
from gsdt_core.models.factory import build_model
from gsdt_core.models.gsdt import TrackletBatch
from gsdt_core.models.heads import HeadSet
from gsdt_core.pipeline import Engine, FrameResult, StreamOptions
from gsdt_core.precision import resolve_precision
from gsdt_core.weights import DEFAULT_WEIGHTS

SAMPLE = Path(__file__).resolve().parents[2] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179" / "img1"


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    files = sorted(SAMPLE.glob("*.jpg"))
    assert len(files) >= 10
    return [cv2.imread(str(p)) for p in files[:10]]


def _perturb_batchnorms(model: torch.nn.Module) -> None:
    """Non-trivial BN statistics and DCN offsets, so that folding and deformable sampling are really exercised."""
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.rand(m.num_features, generator=g) * 0.2 - 0.1)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.weight.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.bias.copy_(torch.rand(m.num_features, generator=g) * 0.2 - 0.1)
            if isinstance(m, ModulatedDeformConv2d):
                m.conv_offset_mask.weight.normal_(0.0, 0.02, generator=g)
                m.conv_offset_mask.bias.normal_(0.0, 0.5, generator=g)


@pytest.mark.parametrize("config", [
    light_config().replace(input_width=160, input_height=128, name="t-light"),
    paper_config().replace(input_width=128, input_height=96, num_gnn_layers=2, head_conv=32, emb_dim=16,
                           name="t-paper"),
], ids=["mobilenet", "dla34-dcn"])
def test_fused_fp32_network_equals_the_reference(config, frames: list[np.ndarray]) -> None:
    torch.manual_seed(0)
    model = build_model(config).eval()
    _perturb_batchnorms(model)
    net = build_inference_net(model, resolve_precision("fp32", torch.device("cpu")))
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.backbone.modules())
    chw, _ = letterbox_image(frames[0], config.input_width, config.input_height)
    x = torch.from_numpy(chw)[None]
    boxes = torch.tensor([[30.0, 20.0, 60.0, 90.0], [80.0, 10.0, 110.0, 70.0]])
    tracklets = TrackletBatch(torch.randn(2, model.channels), boxes, torch.zeros(2, dtype=torch.long))
    with torch.inference_mode():
        ref = model(x, tracklets)
        got = net.forward_features(net.backbone(x.contiguous(memory_format=torch.channels_last)), tracklets)
    torch.testing.assert_close(got.features, ref.features, atol=2e-4, rtol=1e-3)
    assert set(got.layers) == set(ref.layers)
    for layer in ref.layers:
        for name, value in ref.layers[layer].items():
            torch.testing.assert_close(got.layers[layer][name], value, atol=5e-4, rtol=1e-3,
                                       msg=lambda m, layer=layer, name=name: f"layer {layer} {name}: {m}")


@pytest.mark.parametrize("residual", [True, False])
@pytest.mark.parametrize("aggr", ["add", "mean"])
def test_collapsed_gnn_gives_the_layer_by_layer_last_map(residual: bool, aggr: str) -> None:
    """CollapsedGNN: pixels outside every window through the composed affine map, the windows' subgraph layer by
    layer -- the same last-layer map as GSDT's full graph, with tracklets in two images, one at a border."""
    cfg = light_config().replace(input_width=160, input_height=128, num_gnn_layers=3, gnn_residual=residual,
                                 gnn_aggr=aggr, name="t-light")
    torch.manual_seed(1)
    model = build_model(cfg).eval()
    net = build_inference_net(model, resolve_precision("fp32", torch.device("cpu")))
    assert isinstance(net, CollapsedGNN)
    features = torch.randn(2, model.channels, 32, 40).contiguous(memory_format=torch.channels_last)
    boxes = torch.tensor([[30.0, 20.0, 60.0, 90.0], [0.0, 0.0, 12.0, 30.0], [100.0, 60.0, 150.0, 128.0]])
    tracklets = TrackletBatch(torch.randn(3, model.channels), boxes, torch.tensor([0, 0, 1]))
    with torch.inference_mode():
        for tr in (tracklets, None):
            ref = model.layer_maps(features, tr, [3])[3]
            got = net.layer_maps(features, tr, [3])[3]
            torch.testing.assert_close(got, ref, atol=1e-4, rtol=1e-4)
        # an intermediate layer asked for: the layer-by-layer path, the same maps
        both = net.layer_maps(features, tracklets, [1, 3])
        torch.testing.assert_close(both[1], model.layer_maps(features, tracklets, [1])[1], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("kernel", [1, 3])
@pytest.mark.parametrize("channels_last", [True, False])
def test_sparse_heads_give_the_dense_heads_detections(kernel: int, channels_last: bool) -> None:
    """FusedHeadSet.detect reads wh / reg / id only at the peaks: the detections equal decode() of the original
    heads' dense maps, peaks on the border (where the k x k neighbourhood is padded) included."""
    torch.manual_seed(3)
    heads = HeadSet(16, 24, 12, kernel=kernel).eval()
    with torch.no_grad():
        for m in heads.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.bias.normal_(0.0, 0.3)
    feat = torch.randn(2, 16, 20, 28)
    if channels_last:
        feat = feat.contiguous(memory_format=torch.channels_last)
    fused = FusedHeadSet(heads, torch.float32, channels_last=True)
    with torch.inference_mode():
        ref = decode(heads(feat), k=32, down_ratio=4)
        got = fused.detect(feat, 32, 4)
    torch.testing.assert_close(got.scores, ref.scores, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got.boxes, ref.boxes, atol=1e-3, rtol=1e-4)
    torch.testing.assert_close(got.embeddings, ref.embeddings, atol=1e-4, rtol=1e-4)
    _, inds = top_peaks(heads.hm(feat), 32)
    ys, xs = inds // 28, inds % 28
    assert bool(((ys == 0) | (ys == 19) | (xs == 0) | (xs == 27)).any()), "no peak on the border was tested"


@pytest.mark.parametrize("config", [
    light_config().replace(input_width=160, input_height=128, name="t-light"),
    paper_config().replace(input_width=128, input_height=96, num_gnn_layers=1, head_conv=32, emb_dim=16,
                           name="t-paper"),
], ids=["mobilenet", "dla34-dcn"])
def test_bf16_network_stays_close_to_fp32(config, frames: list[np.ndarray]) -> None:
    torch.manual_seed(0)
    model = build_model(config).eval()
    _perturb_batchnorms(model)
    net = build_inference_net(model, resolve_precision("bf16", torch.device("cpu")))
    chw, _ = letterbox_image(frames[0], config.input_width, config.input_height)
    x = torch.from_numpy(chw)[None]
    with torch.inference_mode():
        ref = model(x, None, head_layers=[config.num_gnn_layers])
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = net(x.contiguous(memory_format=torch.channels_last), None, head_layers=[config.num_gnn_layers])
    assert got.features.dtype == torch.bfloat16
    outs = got.layers[config.num_gnn_layers]
    assert outs["hm"].dtype == outs["wh"].dtype == outs["reg"].dtype == torch.float32  # small heads in fp32
    for name, value in ref.layers[config.num_gnn_layers].items():
        err = (outs[name].float() - value).abs().max().item()
        scale = value.abs().max().item()
        assert err <= 0.03 * scale + 1e-4, f"{name}: max error {err} for values up to {scale}"


@pytest.mark.parametrize("offset_scale", [1.0, 8.0], ids=["near", "far-outside"])
def test_fast_deformable_conv_matches_the_plain_one(offset_scale: float) -> None:
    torch.manual_seed(1)
    dcn = ModulatedDeformConv2d(8, 6).eval()
    with torch.no_grad():
        dcn.conv_offset_mask.weight.normal_(0.0, 0.3)
        dcn.conv_offset_mask.bias.normal_(0.0, offset_scale)
        dcn.bias.normal_()
    fast = FastDeformConv(dcn, None, None, torch.float32, channels_last=True)
    x = torch.randn(2, 8, 11, 13)
    with torch.inference_mode():
        expected = dcn(x)
        torch.testing.assert_close(fast(x), expected, atol=1e-4, rtol=1e-4)  # embedding_bag sampling (CPU)
        fast.BAND_BYTES = 7 * 9 * 8 * 4  # bands of 7 output pixels: 286 = 40 x 7 + 6, across rows and images
        torch.testing.assert_close(fast(x), expected, atol=1e-4, rtol=1e-4)
        om = fast.offset_conv(x)
        torch.testing.assert_close(fast._deform_grid(x, om), expected, atol=1e-4, rtol=1e-4)  # the CUDA path


def test_letterbox_into_gives_the_reference_values(frames: list[np.ndarray]) -> None:
    for image, (tw, th) in ((frames[0], (320, 256)), (frames[1][:300, :200].copy(), (256, 256)),
                            (frames[2], (640, 480))):
        chw, lb = letterbox_image(image, tw, th)
        out = np.empty((th, tw, 3), dtype=np.float32)
        lb2 = letterbox_into(image, out)
        assert lb2 == lb
        np.testing.assert_array_equal(out.transpose(2, 0, 1), chw)
        # resized ahead (on a decode thread), padded and scaled in the step: the same input
        out2 = np.full_like(out, np.nan)
        assert letterbox_into(prepare_frame(image, tw, th), out2) == lb
        np.testing.assert_array_equal(out2, out)
    with pytest.raises(ValueError, match="prepared for a 320x256 input, the network takes 640x480"):
        letterbox_into(prepare_frame(frames[0], 320, 256), np.empty((480, 640, 3), dtype=np.float32))


def test_auto_precision_falls_back_to_fp32_without_fast_bf16(monkeypatch: pytest.MonkeyPatch) -> None:
    import gsdt_core.precision as precision

    monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: False)
    assert precision.resolve_precision("auto", torch.device("cpu")).name == "fp32"
    monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: True)
    assert precision.resolve_precision("auto", torch.device("cpu")).name == "bf16"


def _tracks(results: list[FrameResult]) -> list[list[tuple[int, str, tuple[float, ...], float]]]:
    return [[(t.track_id, t.state, t.box, t.score) for t in r.tracks] for r in results]


def _engine_pair() -> tuple[Engine, Engine, StreamOptions]:
    """fp32 and bf16 engines on one network: the bundled model when it exists, else a detecting random init.
    With the bundled model the bf16 engine is the one the service runs (``auto``: bf16-mixed)."""
    if DEFAULT_WEIGHTS.is_file():
        fp32 = Engine.load(None, precision="fp32")
        bf16 = Engine(fp32.model, precision="bf16", mixed=True)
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
    # may fall on either side and start or end a track a frame apart: most boxes and nearly all ids agree.
    h, w = frames[0].shape[:2]
    cfg = fp32.config
    cell = cfg.down_ratio / min(cfg.input_width / w, cfg.input_height / h)
    boxes, ids = track_agreement(a, b, box_tol=cell + 1.0)
    assert boxes >= 0.75 and ids >= 0.9, f"bf16 vs fp32: {boxes:.0%} of boxes matched, {ids:.0%} ids agree"
    if DEFAULT_WEIGHTS.is_file():
        # ... and the bf16 tracks are as good against the ground truth (measured: HOTA 56.5 fp32, 60.2 bf16-mixed)
        from gsdt_core.evaluation import evaluate

        gt = SAMPLE.parent / "gt" / "gt.txt"
        r32 = evaluate(gt, _write_mot(a, tmp_path / "fp32.txt")).combined
        r16 = evaluate(gt, _write_mot(b, tmp_path / "bf16.txt")).combined
        for metric in ("HOTA", "MOTA", "IDF1"):
            assert r16[metric] >= r32[metric] - 2.0, f"{metric}: bf16 {r16[metric]:.2f} vs fp32 {r32[metric]:.2f}"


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
        # int8 beside the baseline on the light model (bundled weights and their calibration), skipped on paper
        expected = {"fp32-eager", "bf16", "auto"} | ({"int8"} if name == "light" else set())
        assert set(entry["variants"]) == expected, name
        assert entry["skipped_variants"] == ([] if name == "light" else ["int8"])
        assert entry["baseline"]["variant"] == "fp32-eager"
        # the fast path's FLOPs are its own (three heads at the peaks only), not the eager reference's
        assert entry["variants"]["bf16"]["gflop_per_frame"] < entry["baseline"]["gflop_per_frame"]


def test_bench_batches_streams_and_gives_frames_per_stream(capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main

    code = main(["bench", "--json", "--skip-service", "--configs", "light", "--light-input", "128x96",
                 "--variants", "bf16", "--frames", "1", "--batch", "3", "--peak-seconds", "0.2"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["batch"] == 3 and report["device"] == "cpu" and report["peak_dtype"] == "bf16"
    for res in report["configs"]["light"]["variants"].values():
        assert res["batch"] == 3
        assert res["extra"]["fps_per_stream"] == pytest.approx(res["model_fps"] / 3)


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


@pytest.mark.parametrize("precision", ["fp32", "bf16"], ids=["collapsed-gnn", "layer-by-layer"])
@pytest.mark.parametrize("config", [
    light_config().replace(input_width=160, input_height=128, name="t-light"),
    paper_config().replace(input_width=128, input_height=96, num_gnn_layers=2, head_conv=32, emb_dim=16,
                           name="t-paper"),
], ids=["mobilenet", "dla34-dcn"])
def test_the_device_part_of_a_step_needs_no_value_from_the_device(config, precision: str) -> None:
    """What a step runs on the model's device -- backbone, graph + GNN with tracklets, heads and peak decoding,
    the tracklet crops for the next frame -- depends on the host's data only for its shapes: it runs on the
    meta device, where every operation that must read device values to go on (``.item()``, ``nonzero``,
    boolean masks, ``unique``, ``bincount``: each a device-to-host sync on a GPU) raises. The graph and RoIAlign's
    sampling grid are laid out on the host from the tracklet boxes, which the tracker keeps there."""
    torch.manual_seed(0)
    model = build_model(config).eval()
    net = build_inference_net(model, resolve_precision(precision, torch.device("cpu"))).to("meta")
    assert isinstance(net, CollapsedGNN) == (precision == "fp32")
    meta = torch.device("meta")
    c, layer = model.channels, config.num_gnn_layers
    boxes = torch.tensor([[10.0, 8.0, 40.0, 70.0], [-20.0, 30.0, 12.0, 90.0], [90.0, 40.0, 150.0, 126.0]])
    index = torch.tensor([0, 0, 1])  # host tensors, as the pipeline hands them over
    tracklets = TrackletBatch(torch.empty(3, c, device=meta), boxes, index)
    with torch.inference_mode():
        features = net.backbone(torch.empty(2, 3, config.input_height, config.input_width, device=meta))
        maps = net.layer_maps(features, tracklets, [layer], dtype=torch.float32)
        dets = detect(net.heads[layer], maps[layer], 20, config.down_ratio)
        crops = net.crop_tracklets(features, boxes, index)
    h, w = config.input_height // config.down_ratio, config.input_width // config.down_ratio
    assert features.device == meta and tuple(features.shape) == (2, c, h, w)
    assert dets.scores.device == meta and tuple(dets.scores.shape) == (2, 20)
    assert tuple(dets.boxes.shape) == (2, 20, 4) and tuple(dets.embeddings.shape) == (2, 20, config.emb_dim)
    assert crops.device == meta and tuple(crops.shape) == (3, c)
    # and the checks bite: a data-dependent operation on the device does raise here
    with pytest.raises((NotImplementedError, RuntimeError)):
        torch.unique(dets.scores)


def test_mobilenet_input_normalisation_on_the_hwc_batch_buffer_is_exact() -> None:
    # The pipeline hands the backbone a channels-last view of its [B, H, W, 3] letterbox buffer; the fast path
    # normalises it row by row with tiled mean/std: bit for bit the reference's (x - mean) / std.
    model = build_model(light_config().replace(input_width=160, input_height=128)).eval()
    net = build_inference_net(model, resolve_precision("fp32", torch.device("cpu")))
    hwc = torch.rand(2, 128, 160, 3)
    expected = (hwc.permute(0, 3, 1, 2) - model.backbone.mean) / model.backbone.std
    for x in (hwc.permute(0, 3, 1, 2), hwc.permute(0, 3, 1, 2).contiguous()):
        got = net.backbone._normalize(x)
        assert torch.equal(got, expected)
        assert got.is_contiguous(memory_format=torch.channels_last)
