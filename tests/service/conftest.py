"""Fixtures of the service tests: one small engine, real frames, a live server per settings."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import pytest
import torch

from gsdt_core.pipeline import Engine
from service.settings import Settings

from service_helpers import (
    MOT17_05,
    TUD,
    LiveServer,
    detecting_engine,
    read_bgr,
    sequence_files,
)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread() -> Iterator[None]:
    """One intra-op thread for the tiny test model: on a shared 2-core machine spinning OpenMP threads
    make each step several times slower. Restored after each module."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def engine() -> Engine:
    return detecting_engine()


@pytest.fixture(scope="session")
def tud_jpegs() -> list[bytes]:
    return [p.read_bytes() for p in sequence_files(TUD)]


@pytest.fixture(scope="session")
def tud_images() -> list[np.ndarray]:
    return [read_bgr(p) for p in sequence_files(TUD)]


@pytest.fixture(scope="session")
def mot_jpegs() -> list[bytes]:
    return [p.read_bytes() for p in sequence_files(MOT17_05)]


@pytest.fixture(scope="session")
def mot_images() -> list[np.ndarray]:
    return [read_bgr(p) for p in sequence_files(MOT17_05)]


@pytest.fixture(scope="module")
def server(engine: Engine) -> Iterator[LiveServer]:
    """A server with default settings, shared by a test module."""
    with LiveServer(Settings(), engine) as live:
        yield live


ServerFactory = Callable[..., LiveServer]


@pytest.fixture
def make_server(engine: Engine) -> Iterator[ServerFactory]:
    """Start a server with settings overrides (and optionally another engine); stopped after the test."""
    started: list[LiveServer] = []

    def start(engine_override: object | None = None, **overrides: object) -> LiveServer:
        live = LiveServer(Settings(**overrides), engine_override or engine)
        started.append(live.__enter__())
        return live

    yield start
    for live in reversed(started):
        live.stop()
