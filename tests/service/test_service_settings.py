"""Settings from GSDT_* environment variables."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from service.settings import Settings


def test_environment_variables_are_read(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GSDT_INPUT_SIZE", "640x384")
    monkeypatch.setenv("GSDT_API_KEYS", " one , two,,")
    monkeypatch.setenv("GSDT_MAX_SESSIONS", "5")
    monkeypatch.setenv("GSDT_MAX_BATCH_WAIT_MS", "2.5")
    monkeypatch.setenv("GSDT_WEIGHTS", "/models/x.pt")
    settings = Settings()
    assert settings.input_size == (640, 384)
    assert settings.api_keys == ("one", "two") and settings.auth_enabled
    assert settings.max_sessions == 5 and settings.max_batch_wait_ms == 2.5
    assert settings.weights == "/models/x.pt"


def test_defaults_are_local_and_open(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("GSDT_API_KEYS", "GSDT_HOST", "GSDT_INPUT_SIZE"):
        monkeypatch.delenv(name, raising=False)
    settings = Settings()
    assert not settings.auth_enabled and settings.host == "127.0.0.1" and settings.input_size is None


@pytest.mark.parametrize("value", ["640", "640x380", "axb", "0x0"])
def test_bad_input_size_says_what_is_expected(monkeypatch: pytest.MonkeyPatch, value: str) -> None:
    monkeypatch.setenv("GSDT_INPUT_SIZE", value)
    with pytest.raises(ValidationError, match="GSDT_INPUT_SIZE: expected (WxH|positive multiples of 32)"):
        Settings()


def test_precision_is_read_and_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("GSDT_PRECISION", raising=False)
    assert Settings().precision == "auto" and Settings().warmup
    monkeypatch.setenv("GSDT_PRECISION", " BF16-Mixed ")
    monkeypatch.setenv("GSDT_WARMUP", "false")
    settings = Settings()
    assert settings.precision == "bf16-mixed" and not settings.warmup
    monkeypatch.setenv("GSDT_PRECISION", "int8")
    assert Settings().precision == "int8"
    monkeypatch.setenv("GSDT_PRECISION", "int4")
    with pytest.raises(ValidationError, match="expected one of auto, fp32, bf16, bf16-mixed, fp16, fp16-mixed, int8"):
        Settings()


def test_batching_defaults_to_two_frames_on_a_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("GSDT_MAX_BATCH", raising=False)
    monkeypatch.delenv("GSDT_DEVICE", raising=False)
    assert Settings().max_batch == 2
    assert Settings(device="cuda:0").max_batch == 8
    monkeypatch.setenv("GSDT_MAX_BATCH", "4")
    assert Settings().max_batch == 4  # an explicit value always wins


def test_decode_threads_default_to_one_on_two_cpus_and_the_variable_wins(monkeypatch: pytest.MonkeyPatch) -> None:
    from service.engine import decode_threads

    monkeypatch.delenv("GSDT_DECODE_THREADS", raising=False)
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1})
    assert Settings().decode_threads is None and decode_threads(Settings()) == 1
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: set(range(16)))
    assert decode_threads(Settings()) == 2
    monkeypatch.setenv("GSDT_DECODE_THREADS", "3")
    assert decode_threads(Settings()) == 3
    monkeypatch.setenv("GSDT_DECODE_THREADS", "0")
    with pytest.raises(ValueError, match="decode_threads"):
        Settings()
