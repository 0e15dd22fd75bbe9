"""Loading the service's engine from settings: precision mode, warm-up before requests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gsdt_core.models.checkpoint import save_checkpoint
from gsdt_core.pipeline import Engine
from gsdt_core.precision import cpu_has_fast_bf16
from service.engine import load_engine
from service.settings import Settings

from service_helpers import TUD, detecting_engine, read_bgr, sequence_files


@pytest.fixture(scope="module")
def weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("weights") / "small.pt"
    save_checkpoint(detecting_engine().model, path)
    return path


def _tracks(engine: Engine, images: list[np.ndarray]) -> list[list[tuple[int, tuple[float, ...]]]]:
    state = engine.new_stream()
    return [[(t.track_id, tuple(round(v, 3) for v in t.box)) for t in engine.step(state, im).tracks] for im in images]


# auto on weights without an int8 calibration beside them: the float path
@pytest.mark.parametrize("mode,expected", [("fp32", "fp32"), ("bf16-mixed", "bf16-mixed"), ("bf16", "bf16"),
                                           ("auto", "bf16-mixed" if cpu_has_fast_bf16() else "fp32")])
def test_precision_mode_reaches_the_engine(weights: Path, mode: str, expected: str) -> None:
    if mode.startswith("bf16") and not cpu_has_fast_bf16():
        # an AVX2-only CPU has no oneDNN bf16: the service refuses the setting at start-up, saying so
        with pytest.raises(ValueError, match="bf16 is not available on this CPU"):
            load_engine(Settings(weights=str(weights), precision=mode, warmup=False))
        return
    engine = load_engine(Settings(weights=str(weights), precision=mode, warmup=False))
    assert engine.precision_mode == expected


def test_warmup_leaves_no_trace_in_a_new_stream(weights: Path) -> None:
    """Warm-up runs throwaway streams; the first real stream tracks exactly as on an engine never warmed up."""
    images = [read_bgr(p) for p in sequence_files(TUD)[:4]]
    warm = load_engine(Settings(weights=str(weights), precision="fp32", warmup=True, max_batch=2))
    cold = load_engine(Settings(weights=str(weights), precision="fp32", warmup=False))
    warm_tracks, cold_tracks = _tracks(warm, images), _tracks(cold, images)
    assert any(warm_tracks) and warm_tracks == cold_tracks
    assert warm_tracks[0][0][0] == 1  # ids of the new stream start at 1: no track counter was shared


def test_every_session_option_is_a_stream_option() -> None:
    """service.engine hands a session's options to its stream by name: each must be a StreamOptions field."""
    from api_schemas import SessionOptions
    from gsdt_core.pipeline import StreamOptions

    assert set(SessionOptions.model_fields) <= set(StreamOptions.__dataclass_fields__)
