"""Live sessions: each stream's tracker state, its ordering bookkeeping, idle TTL and a cap."""

from __future__ import annotations

import asyncio
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import Enum
from typing import TYPE_CHECKING

from api_schemas import ErrorKind, FrameResponse, SessionInfo, SessionOptions
from service.auth import ANONYMOUS_TENANT
from service.errors import ApiError, session_not_found

if TYPE_CHECKING:
    from gsdt_core.pipeline import StreamState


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
    last_activity: float  # monotonic seconds
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    last_index: int = 0
    last_response: FrameResponse | None = None
    frame_size: tuple[int, int] | None = None  # width, height of the last frame processed
    streaming: bool = False
    status: SessionStatus = SessionStatus.OPEN
    tenant: str = ANONYMOUS_TENANT  # the opaque owner id (service.auth.tenant_of), never the key itself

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
        new_state: Callable[[SessionOptions], StreamState],
        clock: Callable[[], float] = time.monotonic,
        on_evict: Callable[[Session], None] | None = None,
        max_per_tenant: int | None = None,
    ) -> None:
        self.max_sessions = max_sessions
        self.max_per_tenant = max_per_tenant
        self.ttl_s = ttl_s
        self._new_state = new_state
        self._clock = clock
        self._on_evict = on_evict
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()

    def _expired(self, session: Session, now: float) -> bool:
        return not session.busy and now - session.last_activity > self.ttl_s

    def _evict_locked(self, now: float) -> list[Session]:
        gone = [s for s in self._sessions.values() if self._expired(s, now)]
        for session in gone:
            del self._sessions[session.session_id]
            session.status = SessionStatus.CLOSED
        return gone

    def _report(self, evicted: list[Session]) -> None:
        if self._on_evict is not None:
            for session in evicted:
                self._on_evict(session)

    def create(self, options: SessionOptions, tenant: str) -> Session:
        """A new session of ``tenant``, or 429 when ``max_sessions`` are live or the tenant holds its
        ``max_per_tenant`` (idle ones are evicted first)."""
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

    def get(self, session_id: str, tenant: str) -> Session:
        """The tenant's open session, or 404 (also for one that has just expired, or another tenant's)."""
        now = self._clock()
        evicted: list[Session] = []
        with self._lock:
            session = self._sessions.get(session_id)
            if session is not None and session.tenant != tenant:
                session = None
            elif session is not None and self._expired(session, now):
                del self._sessions[session_id]
                session.status = SessionStatus.CLOSED
                evicted.append(session)
                session = None
        self._report(evicted)
        if session is None:
            raise session_not_found(session_id)
        return session

    def delete(self, session_id: str, tenant: str) -> Session:
        """Close the tenant's session; 404 for an unknown id or another tenant's (which stays open)."""
        with self._lock:
            session = self._sessions.get(session_id)
            if session is not None and session.tenant == tenant:
                del self._sessions[session_id]
            else:
                session = None
        if session is None:
            raise session_not_found(session_id)
        session.status = SessionStatus.CLOSED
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

    def live_tracks(self) -> int:
        return sum(int(s.state.num_live_tracks) for s in self.list())

    def clear(self) -> None:
        with self._lock:
            sessions = list(self._sessions.values())
            self._sessions.clear()
        for session in sessions:
            session.status = SessionStatus.CLOSED
