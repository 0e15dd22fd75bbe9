"""gsdt_core.input_sizer and ``StreamOptions.input_size="auto"``: a stream of near-field people moves to a smaller
input once, and tracks them better there; a stream of small people stays at the full size; the choice survives a
snapshot, and a frame read ahead at the old size is prepared again from its original."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gsdt_core.evaluation import evaluate
from gsdt_core.input_sizer import PROBE_FRAMES, InputSizer, choose_size, size_rungs
from gsdt_core.io.sources import open_source
from gsdt_core.offline import TrackingSummary, track_source
from gsdt_core.pipeline import Engine, StreamOptions, StreamState
from gsdt_core.training.subsequence import make_subsequence

REPO = Path(__file__).resolve().parents[2]
NEAR = REPO / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"  # people ~185 px tall at 768x576
TUD = REPO.parent / "shared" / "data" / "TUD-Stadtmitte"  # its first frames: people ~260 px tall at 768x576
BASE = (768, 576)


def test_rungs_are_multiples_of_32_largest_first() -> None:
    assert size_rungs(BASE) == [(768, 576), (640, 480), (512, 384), (384, 288)]
    rungs = size_rungs((1088, 608))
    assert rungs[0] == (1088, 608) and all(w % 32 == 0 and h % 32 == 0 for w, h in rungs)
    assert [w for w, _ in rungs] == sorted((w for w, _ in rungs), reverse=True)
    assert size_rungs((64, 64)) == [(64, 64)]  # nothing below the smallest side


@pytest.mark.parametrize(("median", "size"), [(90, (768, 576)), (150, (768, 576)), (165, (640, 480)),
                                              (200, (512, 384)), (290, (384, 288)), (900, (384, 288))])
def test_the_largest_size_at_which_the_median_person_fits_the_training_range(median: float,
                                                                              size: tuple[int, int]) -> None:
    assert choose_size(BASE, median, 150.0) == size


def test_the_sizer_decides_once_from_enough_boxes_in_base_input_pixels() -> None:
    sizer = InputSizer(BASE, max_height=150.0, boxes_needed=6)
    # a 1920x1080 frame letterboxes into 768x576 at x0.4: 500 px people are 200 px in the base input
    assert not sizer.observe(np.full(4, 500.0), 1920, 1080)
    assert sizer.size == BASE and not sizer.decided and sizer.median_height == pytest.approx(200.0)
    assert sizer.observe(np.full(5, 500.0), 1920, 1080)  # only 2 of these are needed
    assert sizer.decided and sizer.size == (512, 384)
    assert not sizer.observe(np.full(50, 100.0), 1920, 1080)  # decided: later people change nothing
    assert sizer.size == (512, 384)
    again = InputSizer.from_dict(sizer.to_dict())
    assert (again.size, again.decided, again.base) == ((512, 384), True, BASE)
    sizer.reset()
    assert sizer.size == BASE and not sizer.decided and sizer.median_height is None
    with pytest.raises(ValueError, match="max_height"):
        InputSizer(BASE, max_height=0.0)


def test_the_probe_sees_people_whose_parts_alone_are_tracked_at_the_base() -> None:
    sizer = InputSizer(BASE, max_height=150.0, boxes_needed=6)
    assert sizer.probe_size == (384, 288) and sizer.wants_probe
    # at the base the model tracks heads and legs of 200 px people: 120 px boxes, which alone would keep 768x576
    assert not sizer.observe(np.full(4, 120.0), 768, 576)
    assert not sizer.observe_probe(np.full(3, 200.0), 768, 576)  # 3 of the 6 the probe needs
    assert sizer.probe_median_height == pytest.approx(200.0) and not sizer.decided
    assert sizer.observe_probe(np.full(5, 200.0), 768, 576)  # full, and taller than the model learned: now
    assert sizer.decided and sizer.size == (512, 384) and not sizer.wants_probe
    # tracked boxes decide as before when the probe holds fewer than half the heights, with the larger median
    # when it holds enough (parts only make people look shorter; the probe never makes a stream larger)
    for probe, size in ((np.zeros(0), (768, 576)), (np.full(2, 300.0), (768, 576)), (np.full(3, 300.0), (384, 288)),
                        (np.full(3, 60.0), (640, 480))):
        sizer = InputSizer(BASE, max_height=150.0, boxes_needed=6)
        sizer.observe_probe(probe, 768, 576)
        sizer.observe(np.full(6, 160.0 if size == (640, 480) else 120.0), 768, 576)
        assert sizer.decided and sizer.size == size, (probe, sizer.size)


def test_the_probe_stops_after_its_frames_and_survives_a_snapshot() -> None:
    sizer = InputSizer(BASE, max_height=150.0, boxes_needed=6)
    sizer.observe_probe(np.full(2, 200.0), 1920, 1080)  # 200 px in a 1080p frame: 80 px in the base input
    again = InputSizer.from_dict(sizer.to_dict())
    assert again.probe_median_height == pytest.approx(80.0) and again.wants_probe
    for _ in range(PROBE_FRAMES - 1):
        again.observe_probe(np.zeros(0), 1920, 1080)  # nobody in sight: a far scene, or an empty one
    assert not again.wants_probe and not again.decided
    assert again.observe(np.full(6, 500.0), 1920, 1080) and again.size == (512, 384)  # the tracked boxes decide
    old = {k: v for k, v in sizer.to_dict().items() if k not in ("probe", "probed_frames")}  # before the probe
    assert InputSizer.from_dict(old).wants_probe
    assert InputSizer((64, 64)).wants_probe is False  # the smallest rung is the base: nothing to probe


def test_auto_is_an_input_size_option_and_nothing_else_is() -> None:
    assert StreamOptions(input_size="AUTO").input_size == "auto"
    with pytest.raises(ValueError, match="'auto'"):
        StreamOptions(input_size="big")


@pytest.fixture(scope="module")
def bundled() -> Engine:
    return Engine.load(None, precision="auto")


@pytest.fixture(scope="module")
def far(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # the same frames shrunk x0.45 on a 640x480 canvas: people ~85 px at 768x576, as a distant camera sees them
    # (from the bundled clip, TUD-Stadtmitte frames 141-179 as they are: no development data needed)
    return make_subsequence(NEAR, 1, 39, tmp_path_factory.mktemp("far"), copy_images=True, shrink=0.45)


def _track(engine: Engine, view: Path, size: tuple[int, int] | str | None, out: Path) -> tuple[float, TrackingSummary]:
    with open_source(str(view)) as source:
        summary = track_source(engine, source, out, StreamOptions(fps=25.0, input_size=size), progress=False)
    return float(evaluate(view / "gt" / "gt.txt", out).combined["HOTA"]), summary


def test_near_people_move_the_stream_to_a_smaller_input_and_are_tracked_no_worse(bundled: Engine,
                                                                                 tmp_path: Path) -> None:
    fixed, _ = _track(bundled, NEAR, None, tmp_path / "fixed.txt")
    auto, summary = _track(bundled, NEAR, "auto", tmp_path / "auto.txt")
    assert summary.input_size in ((640, 480), (512, 384)), summary
    assert summary.input_size_chosen_at is not None and summary.input_size_chosen_at <= 15
    # measured on this clip (AMD Zen 3, int8), HOTA at 768x576 throughout -> auto: v3 58.1 -> 64.4 (640x480 from
    # frame 7), v4 56.0 -> 71.0 (640x480 from 6), v5 77.2 -> 78.3 (512x384 from 5): the longer-trained model
    # tracks these people at the full input too, so the smaller one (~1.5x the frames/s) must only not lose
    assert auto > fixed - 1.0, f"auto {auto:.1f} vs fixed {fixed:.1f}"


@pytest.mark.skipif(not TUD.is_dir(), reason="needs ../shared/data/TUD-Stadtmitte (its first frames)")
def test_people_too_tall_for_the_base_are_measured_whole_at_the_probe(bundled: Engine, tmp_path: Path) -> None:
    """TUD-Stadtmitte's first 40 frames (training frames of the bundled model: this checks the size choice, not
    how the model generalises). Their people are ~260 px tall at 768x576, where the model tracks their heads,
    torsos and legs: those boxes' median (~135 px) kept the stream at 768x576 before the probe (HOTA 23.8,
    MOTA -25.9 here); measured whole at 384x288 they move it to 512x384 (HOTA 45.6, MOTA 42.8)."""
    view = make_subsequence(TUD, 1, 40, tmp_path / "views")
    fixed, _ = _track(bundled, view, None, tmp_path / "fixed.txt")
    auto, summary = _track(bundled, view, "auto", tmp_path / "auto.txt")
    assert summary.input_size in ((512, 384), (384, 288)), summary
    assert summary.input_size_chosen_at is not None and summary.input_size_chosen_at <= 10
    assert auto > fixed + 10.0, f"auto {auto:.1f} vs fixed {fixed:.1f}"


def test_small_people_keep_the_full_input(bundled: Engine, far: Path, tmp_path: Path) -> None:
    _, summary = _track(bundled, far, "auto", tmp_path / "auto.txt")
    _, fixed = _track(bundled, far, None, tmp_path / "fixed.txt")
    assert summary.input_size == BASE and summary.input_size_chosen_at is not None
    assert (tmp_path / "auto.txt").read_bytes() == (tmp_path / "fixed.txt").read_bytes()
    assert fixed.input_size == BASE


def _frames(view: Path, n: int) -> list[np.ndarray]:
    with open_source(str(view)) as source:
        return [image for _, (_, image) in zip(range(n), source, strict=False)]


def test_the_choice_survives_a_snapshot_and_stale_prepared_frames_are_prepared_again(bundled: Engine) -> None:
    images = _frames(NEAR, 16)
    straight = bundled.new_stream(StreamOptions(fps=25.0, input_size="auto"))
    rows = [[(t.track_id, t.box) for t in bundled.step(straight, im).tracks] for im in images]
    assert straight.sizer is not None and straight.sizer.decided and straight.input_size != BASE

    state = bundled.new_stream(StreamOptions(fps=25.0, input_size="auto"))
    again: list[list] = []
    for i, im in enumerate(images):
        if i in (3, 12):  # mid-collection and after the choice: a replica restores the stream from its snapshot
            state = StreamState.from_bytes(state.to_bytes())
        # every frame prepared at the base size, as a reader thread ahead of the choice would have it
        again.append([(t.track_id, t.box) for t in bundled.step(state, bundled.prepare(im, BASE)).tracks])
    assert again == rows
    assert state.input_size == straight.input_size
