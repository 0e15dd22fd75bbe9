"""int8 (gsdt_core.quantization): the quantized light backbone on real frames agrees with fp32, the calibration
artefact is checked (missing, damaged, other weights, wrong layout: clear errors), calibration frames never come
from the blind benchmark, and ``gsdt track --precision int8`` / the service settings accept it."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from gsdt_core.pipeline import Engine
from gsdt_core.quantization import (
    CalibrationError,
    Int8BackboneByShape,
    calibration_frames,
    default_calibration_path,
    int8_backbone,
    load_calibration,
    quantize_weights,
    upsample_through_fp32,
)
from gsdt_core.weights import DEFAULT_WEIGHTS

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"
BUNDLED_CALIBRATION = default_calibration_path(DEFAULT_WEIGHTS)
TUD = ROOT.parent / "shared" / "data" / "TUD-Stadtmitte"


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    files = sorted((SAMPLE / "img1").glob("*.jpg"))
    return [cv2.imread(str(p)) for p in files[:3]]


@pytest.fixture(scope="module")
def engines() -> tuple[Engine, Engine]:
    fp32 = Engine.load(precision="fp32")
    int8 = Engine(fp32.model, "cpu", "int8", fp32.weights_description, calibration=BUNDLED_CALIBRATION)
    return fp32, int8


def _cpu_has_vnni() -> bool:
    """The CPU has int8 dot products accumulating in int32 (AVX512-VNNI, AVX-VNNI or AMX), as Linux reports."""
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return any(f in flags for f in ("avx512_vnni", "avx_vnni", "amx_int8"))


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes ``a [N, 4]`` and ``b [M, 4]`` (x1, y1, x2, y2) -> ``[N, M]``."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=-1)
    area = lambda x: np.prod(x[:, 2:] - x[:, :2], axis=-1)  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter + 1e-9)


def test_int8_backbone_and_heatmap_agree_with_fp32_on_real_frames(engines: tuple[Engine, Engine],
                                                                  frames: list[np.ndarray]) -> None:
    """Tolerances: the stride-4 map within 25% relative L2 error of fp32 (bf16-mixed is ~8%), the heatmap's
    probabilities within 0.12 of fp32's everywhere and 0.05 on average, on a CPU with VNNI (AVX512-VNNI, AMX).

    Without VNNI (AVX2 only, e.g. AMD Zen 3) oneDNN multiplies uint8 by int8 with ``vpmaddubsw``, whose pairwise
    sums saturate at int16 where VNNI accumulates in int32: measured there 0.33 relative L2 and 0.16-0.22 max
    heatmap difference on these frames (0.29-0.30 and 0.13-0.19 with 7-bit weights, so saturation is only part
    of it), with tracking no worse than fp32's on both validation views (model card); the bounds there are
    0.4 and 0.25."""
    fp32, int8 = engines
    vnni = _cpu_has_vnni()
    rel_bound, max_bound = (0.25, 0.12) if vnni else (0.4, 0.25)
    net32, net8 = fp32.network(), int8.network()
    assert type(net8.backbone).__name__ == "Int8BackboneByShape"
    assert int8.precision_mode == "int8"
    for image in frames:
        batch, _ = fp32._letterbox_batch([image])
        with torch.inference_mode():
            f32 = net32.backbone(batch)
            f8 = net8.backbone(batch)
            assert f8.dtype == torch.float32 and f8.shape == f32.shape
            rel = float((f8 - f32).norm() / f32.norm())
            assert rel < rel_bound, rel
            h32 = torch.sigmoid(net32.heads[0].heatmap(f32))
            h8 = torch.sigmoid(net8.heads[0].heatmap(f8))
        diff = (h8 - h32).abs()
        assert float(diff.max()) < max_bound and float(diff.mean()) < 0.05, (float(diff.max()), float(diff.mean()))


def test_int8_upsamplings_run_through_fp32_with_the_quantized_kernels_values(engines: tuple[Engine, Engine],
                                                                            frames: list[np.ndarray]) -> None:
    """The converted graph's three FPN upsamplings call ``upsample_through_fp32`` (PyTorch's quantized bilinear
    kernel is scalar: 3-4x slower), which gives the quantized kernel's values on a real frame's stride-8 map
    but for rounding: no value more than one quantization step apart, under 2% of them one step apart."""
    fp32, int8 = engines
    graph = int8.network().backbone.copy_for((1, 3, 576, 768)).quantized.graph
    targets = [n.target for n in graph.nodes if n.op == "call_function"]
    assert torch.nn.functional.interpolate not in targets
    assert targets.count(upsample_through_fp32) == 3
    batch, _ = fp32._letterbox_batch([frames[0]])
    with torch.inference_mode():
        coarse = torch.nn.functional.avg_pool2d(fp32.network().backbone(batch), 2)  # [1, 64, h/2, w/2] real values
        q = torch.quantize_per_tensor(coarse, float(coarse.max()) / 255, 0, torch.quint8)
        q = q.contiguous(memory_format=torch.channels_last)
        size = [2 * q.shape[2], 2 * q.shape[3]]
        ours = upsample_through_fp32(q, size=size, mode="bilinear", align_corners=False)
        theirs = torch.nn.functional.interpolate(q, size=size, mode="bilinear", align_corners=False)
    assert ours.is_quantized and ours.q_scale() == q.q_scale() and ours.q_zero_point() == q.q_zero_point()
    steps = (ours.int_repr().int() - theirs.int_repr().int()).abs()
    assert int(steps.max()) <= 1 and float((steps > 0).float().mean()) < 0.02, (int(steps.max()),
                                                                              float((steps > 0).float().mean()))


def test_int8_tracks_find_the_fp32_detections(engines: tuple[Engine, Engine], frames: list[np.ndarray]) -> None:
    """Over three real frames: at least 85% of fp32's confident detections (score > 0.4) have an int8 one at
    IoU >= 0.5 whose score is within 0.15, and int8 finds about as many (within a third)."""
    fp32, int8 = engines
    s32, s8 = fp32.new_stream(), int8.new_stream()
    matched = total = 0
    n32 = n8 = 0
    for image in frames:
        d32, lb32, _, _ = fp32._detect([s32], [image])
        d8, _, _, _ = int8._detect([s8], [image])
        layer = fp32.model.num_layers
        sc32, bx32, _ = (a[0] for a in d32[layer])
        sc8, bx8, _ = (a[0] for a in d8[layer])
        keep32, keep8 = sc32 > 0.4, sc8 > 0.3
        n32, n8 = n32 + int(keep32.sum()), n8 + int((sc8 > 0.4).sum())
        if not keep32.any():
            continue
        iou = _iou(bx32[keep32], bx8[keep8]) if keep8.any() else np.zeros((int(keep32.sum()), 0))
        for i, score in enumerate(sc32[keep32]):
            total += 1
            ok = (iou[i] >= 0.5) & (np.abs(sc8[keep8] - score) <= 0.15) if iou.shape[1] else np.zeros(0, bool)
            matched += int(ok.any())
    assert total >= 5, total
    assert matched >= 0.85 * total, (matched, total)
    assert abs(n8 - n32) <= max(2, n32 // 3), (n8, n32)


def test_int8_engine_runs_the_step(engines: tuple[Engine, Engine], frames: list[np.ndarray]) -> None:
    _, int8 = engines
    state = int8.new_stream()
    results = [int8.step(state, image) for image in frames]
    assert [r.frame_index for r in results] == [1, 2, 3]
    assert results[-1].tracks, "no tracks on three frames of a busy street"


def test_missing_calibration_is_a_clear_error(tmp_path: Path) -> None:
    missing = tmp_path / "nothing.int8.pt"
    with pytest.raises(CalibrationError, match=r"expected one at .*nothing\.int8\.pt.*gsdt quantize"):
        Engine.load(precision="int8", calibration=missing)
    fp32 = Engine.load(precision="fp32")
    with pytest.raises(CalibrationError, match="none was given"):
        Engine(fp32.model, "cpu", "int8")


def test_damaged_or_foreign_calibration_is_a_clear_error(tmp_path: Path) -> None:
    damaged = tmp_path / "damaged.int8.pt"
    damaged.write_bytes(b"\x00not a torch file" * 10)
    with pytest.raises(CalibrationError, match="not a readable int8 calibration artefact"):
        Engine.load(precision="int8", calibration=damaged)
    other = tmp_path / "other.int8.pt"
    torch.save({"format": "something-else"}, other)
    with pytest.raises(CalibrationError, match="expected format 'gsdt-int8-calibration-v1'"):
        load_calibration(other)
    # The bundled artefact against changed weights: refused by the fingerprint.
    model = Engine.load(precision="fp32").model
    with torch.no_grad():
        next(model.backbone.parameters()).add_(0.01)
    with pytest.raises(CalibrationError, match="calibrated for other weights"):
        Engine(model, "cpu", "int8", calibration=BUNDLED_CALIBRATION)


def test_int8_refuses_a_backbone_it_cannot_quantize() -> None:
    from gsdt_core.config import paper_config

    engine = Engine.from_config(paper_config().replace(input_width=128, input_height=96, name="t-paper"))
    with pytest.raises(ValueError, match="MobileNetV2 backbone"):
        Engine(engine.model, "cpu", "int8", calibration=BUNDLED_CALIBRATION)


@pytest.mark.skipif(not TUD.is_dir(), reason="needs ../shared/data/TUD-Stadtmitte (its training frames)")
def test_calibration_frames_spread_and_refuse_the_blind_benchmark(tmp_path: Path) -> None:
    chosen = calibration_frames([f"{TUD}:1-140"], 4)
    assert [p.name for p in chosen] == ["000018.jpg", "000053.jpg", "000088.jpg", "000123.jpg"]
    pets = tmp_path / "PETS09-S2L1" / "img1"
    pets.mkdir(parents=True)
    cv2.imwrite(str(pets / "000001.jpg"), np.zeros((32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match="blind benchmark"):
        calibration_frames([str(pets.parent)], 1)
    with pytest.raises(ValueError, match="has 179 frames"):
        calibration_frames([f"{TUD}:100-200"], 1)


@pytest.mark.skipif(not TUD.is_dir(), reason="needs ../shared/data/TUD-Stadtmitte (its training frames)")
def test_quantize_writes_an_artefact_the_engine_loads(tmp_path: Path) -> None:
    """``gsdt quantize``'s step end to end on one real training frame at a small input."""
    out = tmp_path / "w.int8.pt"
    calibration = quantize_weights(None, [f"{TUD}:1-140"], out, frames=1, input_size=(320, 256))
    assert calibration.frames == 1 and calibration.input_size == (320, 256)
    assert out.is_file()
    engine = Engine.load(precision="int8", calibration=out, input_size=(320, 256))
    result = engine.step(engine.new_stream(), cv2.imread(str(TUD / "img1" / "000010.jpg")))
    assert result.frame_index == 1


def test_cli_and_settings_take_int8(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main
    from service.settings import Settings

    assert Settings(precision="INT8").precision == "int8"
    code = main(["track", str(SAMPLE), "-o", str(tmp_path / "o.txt"), "--precision", "int8",
                 "--calibration", str(tmp_path / "none.int8.pt"), "--quiet"])
    assert code == 2
    assert "gsdt quantize" in capsys.readouterr().err


def test_auto_int8_keeps_hota_within_one_point_of_fp32_on_the_validation_views(tmp_path: Path) -> None:
    """The rule that puts int8 in ``auto`` (issue 16): on every validation view of the bundled model -- TUD
    frames 141-179 as they are and shrunk x0.45 (people 45-110 px), both held out of its training -- int8's
    HOTA is no more than 1 point below fp32's at the defaults the service and ``gsdt track`` run (the model's
    thresholds, input size ``auto``), on this CPU. Measured at v4 (fp32 / int8): AMD Zen 5 (VNNI) 66.0 / 66.4
    and 72.5 / 72.9; AMD Zen 3 (AVX2) 66.0 / 71.0 and 72.5 / 73.0.

    At the model's fixed 768x576 the large people of the first view stand above the heights it was trained
    on and its scores there are marginal: 39 frames whose HOTA moves by several points with a one-step change
    of a few values (fp32 53.3; int8 48.1 on Zen 5, 56.0 on Zen 3; the model card reads them so), which is
    why the rule is taken where the product runs rather than there."""
    from gsdt_core.evaluation import evaluate
    from gsdt_core.io.sources import MotSequenceSource
    from gsdt_core.offline import track_source
    from gsdt_core.pipeline import StreamOptions
    from gsdt_core.training.subsequence import make_subsequence

    # the x0.45 view from the bundled clip (TUD-Stadtmitte 141-179 as they are): no development data needed
    small = make_subsequence(SAMPLE, 1, 39, tmp_path / "views", copy_images=True, shrink=0.45)
    fp32 = Engine.load(precision="fp32", auto_input_size=True)
    auto = Engine.load(precision="auto", auto_input_size=True)
    assert auto.precision_mode == "int8"
    for view in (SAMPLE, small):
        hota = {}
        for name, engine in (("fp32", fp32), ("auto", auto)):
            out = tmp_path / f"{view.name}-{name}.txt"
            track_source(engine, MotSequenceSource(view), out, StreamOptions(fps=25.0), progress=False)
            hota[name] = evaluate(view / "gt" / "gt.txt", out).combined["HOTA"]
        assert hota["fp32"] > 40.0, hota  # the model tracks this view at all: else the comparison is void
        assert hota["auto"] >= hota["fp32"] - 1.0, (view.name, hota)


def test_int8_backbones_on_two_threads_at_once_keep_the_engine_set(engines: tuple[Engine, Engine],
                                                                     frames: list[np.ndarray]) -> None:
    """The quantized engine is a process-wide setting: a thread whose int8 backbone finishes first must not
    set it back under another thread's running graph (which then failed with "Didn't find engine for
    operation quantized::conv2d_add.X86"), and the engine found before is back once both are done."""
    import threading

    _, int8 = engines
    net = int8.network()
    batch, _ = int8._letterbox_batch([frames[0]])
    with torch.no_grad():
        expected = net.backbone(batch)
    before = torch.backends.quantized.engine
    errors: list[BaseException] = []
    outputs: list[torch.Tensor] = []

    def run() -> None:
        try:
            with torch.no_grad():
                for _ in range(6):
                    outputs.append(net.backbone(batch))
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=run) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(outputs) == 12
    for out in outputs:
        assert torch.equal(out, expected)
    assert torch.backends.quantized.engine == before


def _counted_builds(int8: Engine) -> tuple[list[torch.nn.Module], Callable[[], torch.nn.Module]]:
    """A ``make`` for ``Int8BackboneByShape`` (``int8_backbone`` of the engine's model and calibration) and the list
    of the copies it has built, in order."""
    built: list[torch.nn.Module] = []
    qparams = int8.calibration.state  # type: ignore[union-attr]

    def make() -> torch.nn.Module:
        built.append(int8_backbone(int8.model.backbone, qparams))
        return built[-1]

    return built, make


def test_int8_backbone_keeps_one_copy_per_input_shape_with_the_same_values(engines: tuple[Engine, Engine],
                                                                          frames: list[np.ndarray]) -> None:
    """PyTorch's oneDNN int8 convolution keeps the primitive of its first call's shape and prepares it again on every
    call of another shape (a stream that moved from 768x576 to 512x384 paid that on all 61 convolutions), so each
    input shape gets a converted copy of its own, first called at that shape: the values of a fresh
    ``int8_backbone`` there to the bit; at most ``max_shapes`` copies, the least recently used dropped when it has
    been idle for ``idle_calls`` calls (here 1: at every miss)."""
    fp32, int8 = engines
    model = int8.model
    qparams = int8.calibration.state  # type: ignore[union-attr]
    built, make = _counted_builds(int8)
    by_shape = Int8BackboneByShape(make, max_shapes=2, idle_calls=1)  # builds the first copy at once
    sizes = [(768, 576), (512, 384), (768, 576), (384, 288)]
    with torch.inference_mode():
        for w, h in sizes:
            batch, _ = fp32._letterbox_batch([frames[0]], (w, h))  # [1, 3, h, w]
            fresh = int8_backbone(model.backbone, qparams)(batch)  # its first call at this shape
            assert torch.equal(by_shape(batch), fresh), (w, h)
    assert len(built) == 3  # 768x576, 512x384, 384x288: the first built at construction, two when first seen
    assert by_shape.shapes == [(1, 3, 576, 768), (1, 3, 288, 384)]  # 512x384 dropped, least recently used
    assert by_shape.copy_for((1, 3, 576, 768)) is built[0]
    with pytest.raises(ValueError, match="max_shapes must be at least 1"):
        Int8BackboneByShape(make, max_shapes=0)
    with pytest.raises(ValueError, match="idle_calls must be at least 1"):
        Int8BackboneByShape(make, idle_calls=0)


def test_int8_backbone_runs_more_shapes_than_copies_on_one_overflow_copy_without_rebuilding(
        engines: tuple[Engine, Engine], frames: list[np.ndarray]) -> None:
    """More shapes in use than copies (ten streams at ten input sizes; four sizes at four batch sizes): evicting at
    every miss rebuilt a copy (~0.3 s) at nearly every step. A shape that finds every copy in use runs on one
    shared overflow copy instead, with the same values to the bit, and nothing is built again; a copy idle for
    ``idle_calls`` calls gives its place to the next new shape."""
    fp32, int8 = engines
    model = int8.model
    qparams = int8.calibration.state  # type: ignore[union-attr]
    built, make = _counted_builds(int8)
    by_shape = Int8BackboneByShape(make, max_shapes=2, idle_calls=6)
    sizes = [(384, 288), (512, 384), (640, 480)]
    batches = {size: fp32._letterbox_batch([frames[0]], size)[0] for size in [*sizes, (448, 320)]}
    with torch.inference_mode():
        expected = {size: int8_backbone(model.backbone, qparams)(batch) for size, batch in batches.items()}
        with pytest.warns(RuntimeWarning, match="more than 2 input shapes"):
            for _ in range(3):  # round robin over three shapes with two copies
                for size in sizes:
                    assert torch.equal(by_shape(batches[size]), expected[size]), size
        assert len(built) == 3  # the two copies and the overflow copy, each built once
        assert by_shape.shapes == [(1, 3, 288, 384), (1, 3, 384, 512)]
        assert by_shape.overflow_shapes == {(1, 3, 480, 640)}
        by_shape.OVERFLOW_SHAPES_KEPT = 1  # the record is bounded: another overflow shape runs, unrecorded
        assert torch.equal(by_shape(batches[(448, 320)]), expected[(448, 320)])
        assert by_shape.overflow_shapes == {(1, 3, 480, 640)}
        for _ in range(6):  # 384x288 idle for 6 calls: a new shape takes its place
            assert torch.equal(by_shape(batches[(512, 384)]), expected[(512, 384)])
        assert torch.equal(by_shape(batches[(448, 320)]), expected[(448, 320)])
    assert len(built) == 4
    assert by_shape.shapes == [(1, 3, 384, 512), (1, 3, 320, 448)]


def test_int8_engine_warms_up_a_copy_for_each_size_an_auto_stream_may_move_to(engines: tuple[Engine, Engine]) -> None:
    _, int8 = engines
    engine = Engine(int8.model, "cpu", "int8", int8.weights_description, calibration=BUNDLED_CALIBRATION,
                    auto_input_size=True)
    engine.warmup()
    backbone = engine.network().backbone
    assert isinstance(backbone, Int8BackboneByShape)
    assert sorted(backbone.shapes) == sorted((1, 3, h, w) for w, h in [(768, 576), (640, 480), (512, 384), (384, 288)])
