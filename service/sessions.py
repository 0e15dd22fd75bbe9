"""Live sessions: each stream's tracker state, its ordering bookkeeping, idle TTL and a cap.

With a store (``GSDT_REDIS_URL``, see ``service.store``) every session is also a snapshot in Redis, written after
each frame: a replica that gets a request for a session it does not hold loads it from there and carries on. A
``Session``'s fields are persisted generically: every dataclass field is written (as JSON, by pydantic, and read
back by its annotation) except the tracker state (its own bytes) and the fields marked :func:`transient` (what
belongs to this process: the lock, the monotonic clock, whether a WebSocket is attached here). A new field is
one line in ``Session`` and nothing else.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import threading
import time
import typing
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import Enum
from functools import cache
from typing import TYPE_CHECKING, Any, Protocol

from pydantic import TypeAdapter, ValidationError

from api_schemas import ErrorKind, FrameResponse, SessionInfo, SessionOptions, SessionUpdate
from service.auth import ANONYMOUS_TENANT
from service.counts import counts_out
from service.errors import ApiError, session_not_found
from service.store import RedisStore, StoreUnavailable, WriteOutcome

if TYPE_CHECKING:
    from gsdt_core.pipeline import StreamState

log = logging.getLogger(__name__)

TRANSIENT = "gsdt.transient"
# A session counts as active (``SessionManager.active_count``: the streams the inference worker may wait for to
# fill a batch) for this long after its last frame, or while one of its REST requests is in flight.
ACTIVE_WINDOW_S = 1.0


class StateFactory(Protocol):
    """A session's tracker stream from its options (``service.engine.state_factory``); with ``previous``, a
    stream continuing that one, which another model made (new tracks, the frame count and ids going on)."""

    def __call__(self, options: SessionOptions, previous: StreamState | None = None) -> StreamState: ...


class StateUpdater(Protocol):
    """Gives a session's stream its new options between frames (``service.engine.state_updater``); raises
    ApiError (422) and leaves the stream unchanged where they do not fit."""

    def __call__(self, options: SessionOptions, state: StreamState) -> None: ...


def transient(**kwargs: Any) -> Any:
    """A ``Session`` field that belongs to this process and is not written to the store."""
    return field(metadata={TRANSIENT: True}, **kwargs)


class SessionStatus(str, Enum):
    OPEN = "open"
    CLOSED = "closed"  # deleted or evicted; an in-flight frame may still finish


def _utcnow() -> datetime:
    return datetime.now(UTC)


@dataclass(eq=False)
class Session:
    """One stream. ``lock`` serialises its frames: one at a time, strictly in order."""

    session_id: str
    options: SessionOptions
    state: StreamState
    created_at: datetime
    last_activity_at: datetime
    last_activity: float = transient()  # monotonic seconds (this process's clock)
    lock: asyncio.Lock = transient(default_factory=asyncio.Lock)
    last_index: int = 0
    last_response: FrameResponse | None = None
    frame_size: tuple[int, int] | None = None  # width, height of the last frame processed
    tenant: str = ANONYMOUS_TENANT  # the opaque owner id (service.auth.tenant_of), never the key itself
    streaming: bool = transient(default=False)  # a WebSocket is attached here
    status: SessionStatus = transient(default=SessionStatus.OPEN)
    # the store's version this copy was loaded from or last written as (None: never stored); dirty: frames
    # processed since then that are not in the store (it was down)
    store_version: int | None = transient(default=None)
    dirty: bool = transient(default=False)
    # set (and replaced) when a frame is recorded or a REST request of the session ends or stops waiting: what a
    # REST frame sent ahead of its predecessors waits on; requests: the REST requests of this session being
    # answered now, waiting: those of them waiting for the frames before theirs
    progress: asyncio.Event = transient(default_factory=asyncio.Event)
    requests: int = transient(default=0)
    waiting: int = transient(default=0)

    def _signal(self) -> None:
        done, self.progress = self.progress, asyncio.Event()
        done.set()

    def close(self) -> None:
        """The session is gone from this replica (deleted, expired, moved or shut down): its REST frames waiting
        for their turn wake now, to be answered 404, instead of at the end of their wait."""
        self.status = SessionStatus.CLOSED
        self._signal()

    def advanced(self, frame_index: int) -> None:
        """Record that frame ``frame_index`` is the last processed, waking the frames waiting for their turn."""
        self.last_index = frame_index
        self._signal()

    @contextlib.contextmanager
    def request(self) -> Iterator[None]:
        """A REST request of this session, from its arrival to its answer (whatever the answer)."""
        self.requests += 1
        try:
            yield
        finally:
            self.requests -= 1
            self._signal()

    async def wait_for_frame(self, frame_index: int, timeout_s: float, alone_s: float) -> bool:
        """Wait (inside a :meth:`request`) until frame ``frame_index`` has been processed or the session is
        closed: True. False after ``timeout_s``, or once no other request of the session that is not waiting
        itself (one being uploaded, decoded or stepped) has been in flight for ``alone_s``: nothing that could be
        that frame is coming."""
        start = time.monotonic()
        alone_since: float | None = None
        self.waiting += 1
        try:
            while self.last_index < frame_index and self.is_open:
                now = time.monotonic()
                if self.requests > self.waiting:
                    alone_since = None
                elif alone_since is None:
                    alone_since = now
                limit = start + timeout_s if alone_since is None else min(start + timeout_s, alone_since + alone_s)
                if now >= limit:
                    return False
                try:
                    await asyncio.wait_for(self.progress.wait(), limit - now)
                except TimeoutError:
                    continue  # the limits are looked at again
            return True
        finally:
            self.waiting -= 1
            self._signal()

    @property
    def busy(self) -> bool:
        """A frame in flight or a WebSocket attached: never evicted for being idle."""
        return self.lock.locked() or self.streaming

    @property
    def is_open(self) -> bool:
        return self.status is SessionStatus.OPEN

    def info(self, ttl_s: float) -> SessionInfo:
        return SessionInfo(
            session_id=self.session_id,
            options=self.options,
            created_at=self.created_at,
            last_activity=self.last_activity_at,
            frames_processed=int(self.state.frame_index),
            last_frame_index=self.last_index,
            live_tracks=int(self.state.num_live_tracks),
            streaming=self.streaming,
            idle_ttl_s=ttl_s,
            input_size=self.state.input_size,
            model=getattr(self.state, "model", None),  # a stand-in engine's state may not record it
            counts=counts_out(self.state.counters.totals()) if hasattr(self.state, "counters") else [],
        )


@cache
def _persisted() -> dict[str, TypeAdapter[Any]]:
    """Each persisted field of ``Session`` with the pydantic adapter of its annotation."""
    from gsdt_core.pipeline import StreamState

    hints = typing.get_type_hints(Session, localns={"StreamState": StreamState})
    return {
        f.name: TypeAdapter(hints[f.name])
        for f in dataclasses.fields(Session)
        if not f.metadata.get(TRANSIENT) and f.name != "state"
    }


def session_meta(session: Session) -> bytes:
    """The persisted fields of ``session`` (all but the tracker state and the transient ones) as JSON."""
    return json.dumps(
        {name: adapter.dump_python(getattr(session, name), mode="json") for name, adapter in _persisted().items()},
        separators=(",", ":"),
    ).encode()


def session_from_snapshot(
    meta: bytes, state: StreamState, version: int, now: float
) -> Session:
    """The ``Session`` that :func:`session_meta` wrote; ``ValueError`` when the record does not fit."""
    try:
        raw = json.loads(meta)
        if not isinstance(raw, dict):
            raise ValueError(f"expected a JSON object, got {type(raw).__name__}")
        values = {name: adapter.validate_python(raw[name]) for name, adapter in _persisted().items() if name in raw}
        return Session(state=state, last_activity=now, store_version=version, **values)
    except (ValidationError, TypeError, json.JSONDecodeError) as exc:
        raise ValueError(f"stored session does not fit this version's Session: {exc}") from exc


def store_unavailable(session_id: str, reason: str) -> ApiError:
    return ApiError(
        503,
        ErrorKind.STORE_UNAVAILABLE,
        f"session {session_id!r} is not held by this replica and the session store cannot be reached ({reason}); "
        "retry shortly",
        expected="a reachable session store",
        received="store down",
        headers={"Retry-After": "1"},
    )


def session_conflict(session_id: str, ours: int | None, theirs: int | None) -> ApiError:
    return ApiError(
        409,
        ErrorKind.SESSION_CONFLICT,
        f"session {session_id!r} was advanced by another replica (stored version {theirs}, this replica had "
        f"{ours}); this replica dropped its stale copy: retry the frame (the next request loads the current one)",
        expected=ours,
        received=theirs,
    )


class SessionManager:
    """Creates, finds, lists, deletes and evicts sessions; every method is safe to call concurrently.

    Each session belongs to the tenant that created it: another tenant finds, lists and deletes nothing of it
    (404 with the body of an unknown id, which does not say that it exists). ``max_per_tenant`` (None: none)
    caps one tenant's live sessions below the global ``max_sessions``.
    """

    def __init__(
        self,
        max_sessions: int,
        ttl_s: float,
        new_state: StateFactory,
        clock: Callable[[], float] = time.monotonic,
        on_evict: Callable[[Session], None] | None = None,
        max_per_tenant: int | None = None,
        store: RedisStore | None = None,
        load_state: Callable[[bytes], StreamState] | None = None,
        on_load: Callable[[Session], None] | None = None,
        update_state: StateUpdater | None = None,
    ) -> None:
        self.max_sessions = max_sessions
        self._update_state = update_state
        self.max_per_tenant = max_per_tenant
        self.ttl_s = ttl_s
        self._new_state = new_state
        self._clock = clock
        self._on_evict = on_evict
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()
        self.store = store
        self._load_state = load_state
        self._on_load = on_load
        # ids deleted here while the store was down, deleted there when it is back (bounded: beyond it, the
        # snapshots' TTL removes them)
        self._pending_deletes: set[str] = set()
        self.last_snapshot_bytes = 0  # state + meta of the last snapshot written (what one session costs in Redis)

    def carry_on(self, session: Session) -> None:
        """Give ``session`` a stream of this replica's model that continues its own, which another model made
        (``Engine.carry_on``). Call it under the session's lock, between frames."""
        session.state = self._new_state(session.options, session.state)

    def _expired(self, session: Session, now: float) -> bool:
        return not session.busy and now - session.last_activity > self.ttl_s

    def _evict_locked(self, now: float) -> list[Session]:
        gone = [s for s in self._sessions.values() if self._expired(s, now)]
        for session in gone:
            del self._sessions[session.session_id]
            session.close()
        return gone

    def _report(self, evicted: list[Session]) -> None:
        if self._on_evict is not None:
            for session in evicted:
                self._on_evict(session)

    def create(self, options: SessionOptions, tenant: str, owned: int | None = None) -> Session:
        """A new session of ``tenant``, or 429 when ``max_sessions`` are live here or the tenant holds its
        ``max_per_tenant`` (idle ones are evicted first). ``owned``: the tenant's sessions as the store counts
        them over every replica (None: the ones held here)."""
        state = self._new_state(options)
        now = self._clock()
        stamp = _utcnow()
        with self._lock:
            evicted = self._evict_locked(now)
            if len(self._sessions) >= self.max_sessions:
                self._report(evicted)
                raise ApiError(
                    429,
                    ErrorKind.TOO_MANY_SESSIONS,
                    f"the server holds its maximum of {self.max_sessions} live sessions; delete one or retry "
                    f"after idle sessions expire ({self.ttl_s:g} s without frames)",
                    expected=f"fewer than {self.max_sessions} live sessions",
                    received=len(self._sessions),
                    headers={"Retry-After": str(max(1, int(self.ttl_s)))},
                )
            if self.max_per_tenant is not None:
                if owned is None:
                    owned = sum(1 for s in self._sessions.values() if s.tenant == tenant)
                if owned >= self.max_per_tenant:
                    self._report(evicted)
                    raise ApiError(
                        429,
                        ErrorKind.SESSION_QUOTA_EXCEEDED,
                        f"this API key holds {owned} live sessions, its quota (GSDT_MAX_SESSIONS_PER_KEY) is "
                        f"{self.max_per_tenant}; delete one or retry after idle ones expire ({self.ttl_s:g} s "
                        "without frames)",
                        expected=f"fewer than {self.max_per_tenant} live sessions of this API key",
                        received=owned,
                        headers={"Retry-After": str(max(1, int(self.ttl_s)))},
                    )
            session = Session(
                session_id=uuid.uuid4().hex,
                options=options,
                state=state,
                created_at=stamp,
                last_activity_at=stamp,
                last_activity=now,
                tenant=tenant,
            )
            self._sessions[session.session_id] = session
        self._report(evicted)
        return session

    def _local(self, session_id: str) -> Session | None:
        """This replica's open copy of the session, whoever owns it (None: not here, or just expired)."""
        now = self._clock()
        evicted: list[Session] = []
        with self._lock:
            session = self._sessions.get(session_id)
            if session is not None and self._expired(session, now):
                del self._sessions[session_id]
                session.close()
                evicted.append(session)
                session = None
        self._report(evicted)
        return session

    def touch(self, session: Session) -> None:
        session.last_activity = self._clock()
        session.last_activity_at = _utcnow()

    def evict_idle(self) -> list[str]:
        with self._lock:
            evicted = self._evict_locked(self._clock())
        self._report(evicted)
        return [s.session_id for s in evicted]

    def list(self, tenant: str | None = None) -> list[Session]:
        """The tenant's live sessions; every tenant's with None (for the server's own totals)."""
        with self._lock:
            return [s for s in self._sessions.values() if tenant is None or s.tenant == tenant]

    def live_count(self) -> int:
        return len(self._sessions)

    def active_count(self, within_s: float = ACTIVE_WINDOW_S) -> int:
        """Sessions sending frames now: a frame processed (or the session made) within ``within_s`` seconds, or a
        REST request of it in flight. What the inference worker waits for to fill a batch: an idle session
        (a paused camera, a client gone without deleting) must not hold every other stream's frames back."""
        cutoff = self._clock() - within_s
        with self._lock:
            return sum(1 for s in self._sessions.values() if s.last_activity >= cutoff or s.requests > 0)

    def live_tracks(self) -> int:
        return sum(int(s.state.num_live_tracks) for s in self.list())

    def free_count(self) -> int:
        return max(0, self.max_sessions - len(self._sessions))

    def _drop(self, session: Session) -> None:
        """Forget this replica's copy (another replica has the session now, or deleted it)."""
        with self._lock:
            if self._sessions.get(session.session_id) is session:
                del self._sessions[session.session_id]
        session.close()

    # -- with the store ---------------------------------------------------------------------------------

    async def open(self, options: SessionOptions, tenant: str) -> Session:
        """A new session of ``tenant`` (429 when full or over its quota). With a store it is written there at once
        and not kept here: whichever replica gets its frames (the balancer hashes on the id) loads it, and the
        tenant's quota counts its sessions in the store (every replica's). With the store down it stays here."""
        owned: int | None = None
        if self.store is not None and self.max_per_tenant is not None and self.store.up:
            try:
                owned = await self.store.count_owned(tenant)
            except StoreUnavailable:
                owned = None  # counted here, as without a store
        session = self.create(options, tenant, owned)
        if self.store is None:
            return session
        async with session.lock:
            await self.save(session)
        if session.store_version is not None:
            self._drop(session)
            session.status = SessionStatus.OPEN  # the returned object only describes it
        return session

    async def save(self, session: Session) -> float | None:
        """Write ``session``'s snapshot (the caller holds its lock); the milliseconds the write took, or None when
        there is no store or it is down (the session is then dirty: written again when the store is back).

        Raises 409 ``session_conflict`` when another replica wrote a newer version, 404 when one deleted it; this
        replica's copy is dropped either way."""
        store = self.store
        if store is None:
            return None
        if not store.up:
            session.dirty = True
            return None
        state = session.state.to_bytes()
        meta = session_meta(session)
        result = await store.write(session.session_id, session.store_version, state, meta)
        if result.outcome is WriteOutcome.WRITTEN:
            session.store_version = result.version
            session.dirty = False
            self.last_snapshot_bytes = len(state) + len(meta)
            return result.ms
        if result.outcome is WriteOutcome.UNAVAILABLE:
            session.dirty = True
            return None
        ours = session.store_version
        self._drop(session)
        if result.outcome is WriteOutcome.CONFLICT:
            log.warning("session %s: another replica wrote version %s (this one had %s); dropped the stale copy",
                        session.session_id, result.version, ours)
            raise session_conflict(session.session_id, ours, result.version)
        raise session_not_found(session.session_id)

    async def update(self, session: Session, update: SessionUpdate) -> None:
        """Give ``session`` the options of ``update`` from its next frame on (a frame in flight finishes first:
        this waits for the session's lock), and write its snapshot. 422 where the merged options do not fit
        together, the session then unchanged."""
        if self._update_state is None:
            raise ApiError(501, ErrorKind.INVALID_REQUEST, "this server cannot change a session's options")
        changes = update.model_dump(exclude_unset=True)
        async with session.lock:
            try:
                merged = SessionOptions.model_validate({**session.options.model_dump(), **changes})
            except ValidationError as exc:
                first = exc.errors()[0]
                raise ApiError(
                    422,
                    ErrorKind.INVALID_REQUEST,
                    f"the session's options with this update do not fit together: {first['msg']}",
                    expected="det_thresh <= high_thresh <= new_track_thresh, counter names unique",
                    received=", ".join(sorted(changes)),
                ) from exc
            self._update_state(merged, session.state)
            session.options = merged
            self.touch(session)
            await self.save(session)

    async def fetch(self, session_id: str, tenant: str) -> Session:
        """The tenant's session, from this replica's memory or, with a store, from Redis: 404 when neither has it
        or it is another tenant's (the body of an unknown id: its existence is not revealed); 503 when it is not
        here and the store is down."""
        session = await self._fetch_any(session_id)
        if session.tenant != tenant:
            raise session_not_found(session_id)
        return session

    async def _fetch_any(self, session_id: str) -> Session:
        """The session, whoever owns it. A copy held here that another replica has advanced since is dropped and
        the current one loaded."""
        session = self._local(session_id)
        store = self.store
        if store is None:
            if session is None:
                raise session_not_found(session_id)
            return session
        if session is not None:
            if not store.up or session.busy:  # busy: this replica is the one writing it
                return session
            try:
                version, deleted = await store.version(session_id)
            except StoreUnavailable:
                return session
            if session.is_open and session.busy:  # a frame of it started here meanwhile
                return session
            if session.is_open and version is None:
                if deleted:  # deleted by another replica
                    self._drop(session)
                    raise session_not_found(session_id)
                return session  # not stored (Redis lost it, or it was down): ours is the copy, written next frame
            if session.is_open and session.store_version is not None and version is not None \
                    and version <= session.store_version:
                return session
            if session.is_open:
                log.info("session %s: stored version %s is newer than this replica's %s; loading it",
                         session_id, version, session.store_version)
                self._drop(session)
        if not store.up:
            raise store_unavailable(session_id, store.last_error or "down")
        try:
            snapshot = await store.load(session_id)
        except StoreUnavailable as exc:
            raise store_unavailable(session_id, str(exc)) from exc
        if snapshot is None:
            raise session_not_found(session_id)
        if self._load_state is None:
            raise RuntimeError("SessionManager has a store but no load_state")
        try:
            loaded = session_from_snapshot(snapshot.meta, self._load_state(snapshot.state), snapshot.version,
                                           self._clock())
        except ValueError as exc:
            log.error("session %s: the stored snapshot cannot be read: %s", session_id, exc)
            raise ApiError(500, ErrorKind.INTERNAL, f"the stored session cannot be read: {exc}") from exc
        with self._lock:
            existing = self._sessions.get(session_id)
            if existing is None:
                self._sessions[session_id] = loaded
        if existing is not None:
            return existing
        if self._on_load is not None:
            self._on_load(loaded)
        log.info("session %s loaded from the store (version %d, frame %d)", session_id, snapshot.version,
                 loaded.last_index)
        return loaded

    async def remove(self, session_id: str, tenant: str) -> None:
        """Delete the tenant's session here and in the store (404 when neither has it, or it is another tenant's,
        which stays; 503 when it is not here and the store is down; held here with the store down, it is deleted
        there when the store is back)."""
        local = self._local(session_id)
        if local is None and self.store is not None:
            local = await self._fetch_any(session_id)  # whose it is: the snapshot says (404 / 503 as fetch)
        if local is not None and local.tenant != tenant:
            raise session_not_found(session_id)
        with self._lock:
            local = self._sessions.pop(session_id, None)
        if local is not None:
            local.close()
        store = self.store
        if store is None:
            if local is None:
                raise session_not_found(session_id)
            return
        try:
            existed = await store.delete(session_id)
        except StoreUnavailable as exc:
            if local is None:
                raise store_unavailable(session_id, str(exc)) from exc
            if len(self._pending_deletes) < 4 * self.max_sessions:
                self._pending_deletes.add(session_id)
            return
        if local is None and not existed:
            raise session_not_found(session_id)

    async def resync(self) -> int:
        """After the store came back: the deletes it missed, then every dirty session's snapshot. The count
        written."""
        store = self.store
        if store is None:
            return 0
        for session_id in list(self._pending_deletes):
            try:
                await store.delete(session_id)
            except StoreUnavailable:
                return 0
            self._pending_deletes.discard(session_id)
        written = 0
        for session in self.list():
            if not session.dirty or not session.is_open:
                continue
            async with session.lock:
                if not session.dirty or not session.is_open or not store.up:
                    continue
                try:
                    if await self.save(session) is not None:
                        written += 1
                except ApiError as exc:
                    log.warning("session %s not written back: %s", session.session_id, exc)
        return written

    def busy_ids(self) -> tuple[str, ...]:
        return tuple(s.session_id for s in self.list() if s.busy)

    def clear(self) -> None:
        with self._lock:
            sessions = list(self._sessions.values())
            self._sessions.clear()
        for session in sessions:
            session.close()
