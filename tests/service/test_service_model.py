"""``GET /v1/model`` on a live server: the weights' fingerprint, the network, the precision and the thresholds a
session gets by default; behind the API key like the other /v1 routes."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import httpx
import msgpack
import pytest

from gsdt_core.pipeline import Engine
from service.client import AsyncTrackingClient, ServiceError, TrackingClient

from service_helpers import LiveServer


def test_the_model_this_replica_runs(server: LiveServer, engine: Engine) -> None:
    with httpx.Client(base_url=server.url, timeout=30) as http:
        response = http.get("/v1/model")
        assert response.status_code == 200, response.text
        body = response.json()
        assert body["fingerprint"] == engine.model_fingerprint and len(body["fingerprint"]) == 64
        assert body["config"] == "service-test" and body["backbone"] == "mobilenetv2"
        assert body["gnn_layers"] == 1 and body["emb_dim"] == 32 and body["input_size"] == [256, 192]
        assert body["precision"] == engine.precision_mode and body["device"] == "cpu"
        assert body["tracker_defaults"] == {**{k: float(v) for k, v in engine.tracker_defaults.items()},
                                            "prior_thresh": engine.prior_default}
        assert set(body["tracker_defaults"]) >= {"det_thresh", "high_thresh", "new_track_thresh"}
        packed = http.get("/v1/model", headers={"Accept": "application/msgpack"})
        assert packed.headers["content-type"].startswith("application/msgpack")
        assert msgpack.unpackb(packed.content)["fingerprint"] == engine.model_fingerprint
        documented = http.get("/openapi.json").json()
        assert "/v1/model" in documented["paths"] and "ModelInfo" in documented["components"]["schemas"]


def test_the_model_route_needs_the_key(make_server: Callable[..., LiveServer], engine: Engine) -> None:
    live = make_server(api_keys=["k1"])
    with httpx.Client(base_url=live.url, timeout=30) as http:
        refused = http.get("/v1/model")
        assert refused.status_code == 401 and refused.json()["error"] == "unauthorized"
        allowed = http.get("/v1/model", headers={"Authorization": "Bearer k1"})
        assert allowed.status_code == 200 and allowed.json()["fingerprint"] == engine.model_fingerprint


def test_both_clients_read_it(make_server: Callable[..., LiveServer], engine: Engine) -> None:
    live = make_server(api_keys=["k1"])
    with TrackingClient(live.url, api_key="k1") as client:
        info = client.model()
        assert info.fingerprint == engine.model_fingerprint and info.input_size == (256, 192)
    with TrackingClient(live.url, api_key="wrong", use_msgpack=False) as client, \
            pytest.raises(ServiceError) as refused:
        client.model()
    assert refused.value.status == 401 and refused.value.body is not None
    assert refused.value.body.error == "unauthorized"

    async def read() -> str | None:
        async with AsyncTrackingClient(live.url, api_key="k1", use_msgpack=True) as client:
            return (await client.model()).fingerprint

    assert asyncio.run(read()) == engine.model_fingerprint
