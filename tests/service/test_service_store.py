"""The session store on a real redis-server: round trip, TTL, compare-and-set, tombstones, down and back.

Two ``SessionManager`` objects on one Redis stand for two replicas; their tracker states come from the real (small)
engine stepping real frames, so "the same session" means the same tracks and ids.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import Iterator

import numpy as np
import pytest

from api_schemas import ErrorKind, SessionOptions, StoreStatus
from gsdt_core.pipeline import Engine, StreamState
from service.auth import ANONYMOUS_TENANT as ANON
from service.engine import state_factory
from service.errors import ApiError
from service.sessions import TRANSIENT, Session, SessionManager, session_meta
from service.store import RedisStore, WriteOutcome

from cluster_helpers import RedisServer


@pytest.fixture(scope="module")
def redis_server() -> Iterator[RedisServer]:
    with RedisServer() as server:
        yield server


def _manager(engine: Engine, store: RedisStore, max_sessions: int = 8) -> SessionManager:
    return SessionManager(max_sessions, store.ttl_ms / 1000, state_factory(engine), store=store,
                          load_state=StreamState.from_bytes)


def _step(engine: Engine, session: Session, images: list[np.ndarray]) -> None:
    """What the frame processor does to a session per frame (without the HTTP around it)."""
    for image in images:
        result = engine.step(session.state, image)
        session.last_index = result.frame_index
        height, width = image.shape[:2]
        session.frame_size = (width, height)


def test_store_round_trip_ttl_and_compare_and_set(redis_server: RedisServer) -> None:
    async def run() -> None:
        store = RedisStore(redis_server.url, ttl_s=60, prefix="test-cas:")
        assert store.state is StoreStatus.DOWN and await store.ping() and store.state is StoreStatus.UP
        first = await store.write("s1", None, b"state-1", b"{}")
        assert first.outcome is WriteOutcome.WRITTEN and first.version == 1
        snapshot = await store.load("s1")
        assert snapshot is not None and (snapshot.version, snapshot.state, snapshot.meta) == (1, b"state-1", b"{}")
        ttl_ms = redis_server.client().pttl("test-cas:session:s1")
        assert 55_000 < ttl_ms <= 60_000  # type: ignore[operator]
        assert (await store.write("s1", 1, b"state-2", b"{}")).version == 2
        # a writer that still has version 1 (another replica advanced it): refused, nothing overwritten
        stale = await store.write("s1", 1, b"fork", b"{}")
        assert stale.outcome is WriteOutcome.CONFLICT and stale.version == 2
        # a new session whose id exists: refused as well
        assert (await store.write("s1", None, b"fork", b"{}")).outcome is WriteOutcome.CONFLICT
        assert (await store.load("s1")).state == b"state-2"  # type: ignore[union-attr]
        assert await store.version("s1") == (2, False)
        # delete: gone, a tombstone says so, and a late writer does not bring it back
        assert await store.delete("s1") is True
        assert await store.load("s1") is None and await store.version("s1") == (None, True)
        assert (await store.write("s1", 2, b"late", b"{}")).outcome is WriteOutcome.DELETED
        assert await store.load("s1") is None
        # lost by Redis (no tombstone: a restart without persistence): the holder's next write puts it back
        assert (await store.write("s2", None, b"a", b"{}")).version == 1
        redis_server.client().delete("test-cas:session:s2")
        again = await store.write("s2", 1, b"b", b"{}")
        assert again.outcome is WriteOutcome.WRITTEN and again.version == 2
        await store.close()

    asyncio.run(run())


def test_a_session_round_trips_every_field_and_its_tracks(
    redis_server: RedisServer, engine: Engine, tud_images: list[np.ndarray]
) -> None:
    async def run() -> None:
        store_a = RedisStore(redis_server.url, ttl_s=60, prefix="test-rt:")
        store_b = RedisStore(redis_server.url, ttl_s=60, prefix="test-rt:")
        assert await store_a.ping() and await store_b.ping()
        replica_a, replica_b = _manager(engine, store_a), _manager(engine, store_b)
        created = await replica_a.open(SessionOptions(fps=25, det_thresh=0.3), ANON)
        assert replica_a.live_count() == 0  # written to the store, held by whichever replica gets its frames
        held = await replica_a.fetch(created.session_id, ANON)
        _step(engine, held, tud_images[:5])
        async with held.lock:
            write_ms = await replica_a.save(held)
        assert write_ms is not None and held.store_version == 2 and not held.dirty
        # replica B never saw it: loads it, every persisted field equal, the tracker state bit for bit
        moved = await replica_b.fetch(created.session_id, ANON)
        assert moved is not held
        persisted = [f.name for f in dataclasses.fields(Session) if not f.metadata.get(TRANSIENT)]
        assert {"session_id", "options", "created_at", "last_index", "last_response", "frame_size"} <= set(persisted)
        for name in persisted:
            if name != "state":
                assert getattr(moved, name) == getattr(held, name), name
        assert moved.state.to_bytes() == held.state.to_bytes()
        assert session_meta(moved) == session_meta(held)
        # both go on with the same ids and boxes
        reference = engine.new_stream(held.state.options)
        for image in tud_images[:5]:
            engine.step(reference, image)
        expected = [engine.step(reference, image) for image in tud_images[5:8]]
        got = [engine.step(moved.state, image) for image in tud_images[5:8]]
        assert sum(len(r.tracks) for r in expected) > 0
        for g, e in zip(got, expected, strict=True):
            assert [t.track_id for t in g.tracks] == [t.track_id for t in e.tracks]
            np.testing.assert_allclose([t.box for t in g.tracks], [t.box for t in e.tracks], atol=1e-4)
        moved.last_index += 3
        async with moved.lock:
            await replica_b.save(moved)
        assert moved.store_version == 3
        # replica A still has version 2: its write is a 409 session_conflict, and its stale copy is dropped
        _step(engine, held, tud_images[5:6])
        with pytest.raises(ApiError) as conflict:
            async with held.lock:
                await replica_a.save(held)
        assert conflict.value.status_code == 409 and conflict.value.kind is ErrorKind.SESSION_CONFLICT
        assert conflict.value.body.expected == 2 and conflict.value.body.received == 3
        assert replica_a.live_count() == 0 and not held.is_open
        # ... and its next request for the session loads the current one
        current = await replica_a.fetch(created.session_id, ANON)
        assert current.store_version == 3 and current.last_index == moved.last_index
        # a stale copy is also noticed before a frame is processed (not only at the write)
        moved.last_index += 1
        async with moved.lock:
            await replica_b.save(moved)
        fresh = await replica_a.fetch(created.session_id, ANON)
        assert fresh is not current and fresh.store_version == 4 and not current.is_open
        # DELETE on one replica: gone for the other too
        await replica_b.remove(created.session_id, ANON)
        with pytest.raises(ApiError) as gone:
            await replica_a.fetch(created.session_id, ANON)
        assert gone.value.status_code == 404
        with pytest.raises(ApiError):
            await replica_b.remove(created.session_id, ANON)
        await store_a.close()
        await store_b.close()

    asyncio.run(run())


def test_store_down_serves_from_memory_and_writes_back_when_it_returns(
    engine: Engine, tud_images: list[np.ndarray]
) -> None:
    with RedisServer() as redis_server:
        async def run() -> None:
            store = RedisStore(redis_server.url, ttl_s=60, timeout_s=0.5, prefix="test-down:")
            assert await store.ping()
            manager = _manager(engine, store)
            session = await manager.fetch((await manager.open(SessionOptions(), ANON)).session_id, ANON)
            _step(engine, session, tud_images[:2])
            async with session.lock:
                assert await manager.save(session) is not None
            redis_server.kill()
            _step(engine, session, tud_images[2:3])
            start = time.perf_counter()
            async with session.lock:
                assert await manager.save(session) is None  # the write failed: not an error of the frame
            assert time.perf_counter() - start < 2
            assert store.state is StoreStatus.DOWN and session.dirty and store.last_error
            async with session.lock:
                assert await manager.save(session) is None  # down: skipped at once
            # held here: still served; not held here: a clear 503 (the store cannot say whether it exists)
            assert await manager.fetch(session.session_id, ANON) is session
            with pytest.raises(ApiError) as unavailable:
                await manager.fetch("0" * 32, ANON)
            assert unavailable.value.status_code == 503 and unavailable.value.kind is ErrorKind.STORE_UNAVAILABLE
            # back (empty: no persistence): the ping brings the store up, resync writes the dirty session again
            redis_server.start()
            assert await store.ping() and await manager.resync() == 1
            assert not session.dirty
            other = _manager(engine, RedisStore(redis_server.url, ttl_s=60, prefix="test-down:"))
            assert other.store is not None and await other.store.ping()
            copy = await other.fetch(session.session_id, ANON)
            assert copy.last_index == 3 and copy.state.to_bytes() == session.state.to_bytes()
            await store.close()
            await other.store.close()

        asyncio.run(run())


def test_tenants_and_their_quota_hold_across_replicas(redis_server: RedisServer, engine: Engine) -> None:
    """A session in the store is its tenant's on every replica: another tenant's fetch and delete are 404 (it
    stays), and the per-key quota counts the tenant's sessions in the store, wherever they were created."""

    async def run() -> None:
        stores = [RedisStore(redis_server.url, ttl_s=60, prefix="test-tenants:") for _ in range(2)]
        for store in stores:
            assert await store.ping()
        a, b = (SessionManager(8, 60.0, state_factory(engine), store=store, load_state=StreamState.from_bytes,
                               max_per_tenant=2) for store in stores)
        first = await a.open(SessionOptions(), "k-alice")
        with pytest.raises(ApiError) as other:
            await b.fetch(first.session_id, "k-bob")
        assert other.value.status_code == 404 and other.value.kind is ErrorKind.SESSION_NOT_FOUND
        with pytest.raises(ApiError) as other_delete:
            await b.remove(first.session_id, "k-bob")
        assert other_delete.value.status_code == 404
        assert (await b.fetch(first.session_id, "k-alice")).tenant == "k-alice"  # still there, the owner's
        await b.open(SessionOptions(), "k-alice")  # the second, on the other replica
        with pytest.raises(ApiError) as over:
            await a.open(SessionOptions(), "k-alice")  # a holds none of them now: the store counts both
        assert over.value.status_code == 429 and over.value.kind is ErrorKind.SESSION_QUOTA_EXCEEDED
        assert over.value.body.received == 2
        await b.open(SessionOptions(), "k-bob")  # another key is not held back
        await a.remove(first.session_id, "k-alice")
        await a.open(SessionOptions(), "k-alice")  # room again
        for store in stores:
            await store.close()

    asyncio.run(run())
