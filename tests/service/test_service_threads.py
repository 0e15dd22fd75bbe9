"""The model is built on a thread that has ended before the service serves (service.threads): the inference
worker's OpenMP pool is then the process's only one."""

from __future__ import annotations

import asyncio
import threading

import httpx
import pytest

from gsdt_core.pipeline import Engine
from service.settings import Settings
from service.threads import run_in_passing_thread

from service_helpers import TUD, LiveServer, detecting_engine, sequence_files


def test_a_passing_thread_returns_the_result_and_has_ended() -> None:
    seen: list[threading.Thread] = []

    def work(x: int) -> int:
        seen.append(threading.current_thread())
        return x * 2

    assert asyncio.run(run_in_passing_thread(work, 21)) == 42
    assert seen and seen[0] is not threading.main_thread() and not seen[0].is_alive()


def test_a_passing_thread_raises_what_the_function_raised() -> None:
    def fail() -> None:
        raise ValueError("no such checkpoint")

    with pytest.raises(ValueError, match="no such checkpoint"):
        asyncio.run(run_in_passing_thread(fail))


def test_the_service_builds_its_engine_on_a_thread_that_is_gone_when_it_serves() -> None:
    built_on: list[threading.Thread] = []

    def loader(_settings: Settings) -> Engine:
        built_on.append(threading.current_thread())
        engine = detecting_engine()
        engine.warmup((1,), frames=1)  # torch parallel regions on the loading thread
        return engine

    with LiveServer(Settings(warmup=False), loader) as server:
        assert built_on and not built_on[0].is_alive(), "the loading thread outlived the start-up"
        assert built_on[0].name == "gsdt-load"
        sid = httpx.post(f"{server.url}/v1/sessions", json={}).json()["session_id"]
        frame = sequence_files(TUD)[0].read_bytes()
        reply = httpx.post(f"{server.url}/v1/sessions/{sid}/frames", content=frame,
                           headers={"Content-Type": "image/jpeg", "Accept": "application/json"})
        assert reply.status_code == 200, reply.text
        assert reply.json()["frame_index"] == 1
