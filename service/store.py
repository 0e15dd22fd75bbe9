"""The session store on Redis (``GSDT_REDIS_URL``): each session's snapshot, shared by every replica.

One hash per session, ``{prefix}session:{id}``, with three fields: ``version`` (a counter, one more per write),
``state`` (the serialised ``StreamState``) and ``meta`` (the ``Session``'s other fields as JSON, see
``service.sessions``), and the session's idle TTL. A write is one compare-and-set in a Lua script (atomic on the
server, one round trip): it succeeds only when the stored version is the one the writer loaded or wrote last, so a
second replica that advanced the same session turns the stale writer's frame into a conflict instead of a fork.
``DELETE`` leaves a tombstone ``{prefix}deleted:{id}`` (with the TTL), which tells "deleted by a replica" from
"lost by Redis" (a restart without persistence): a lost snapshot is written again by the replica that holds the
session, a deleted one is not.

Unreachable Redis is not an error of the service: the store goes :attr:`StoreStatus.DOWN`, frames are served from
memory (their snapshots are skipped, the sessions marked dirty), a monitor pings every ``GSDT_REDIS_RETRY_S`` and,
once Redis answers, the dirty sessions are written again (see ``SessionManager.resync``).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any, cast

from redis.asyncio import Redis
from redis.asyncio.retry import Retry
from redis.backoff import NoBackoff
from redis.exceptions import RedisError

from api_schemas import StoreStatus

log = logging.getLogger(__name__)


class WriteOutcome(str, Enum):
    WRITTEN = "written"
    CONFLICT = "conflict"  # another replica wrote a newer version
    DELETED = "deleted"  # a replica deleted the session (tombstone)
    UNAVAILABLE = "unavailable"  # Redis did not answer: nothing was written


class StoreUnavailable(RuntimeError):
    """Redis did not answer (or the store is down): the caller serves from memory or says 503."""


@dataclass(frozen=True)
class Snapshot:
    """A session as stored: its version, its serialised tracker state and its other fields (JSON)."""

    version: int
    state: bytes
    meta: bytes

    @property
    def nbytes(self) -> int:
        return len(self.state) + len(self.meta)


@dataclass(frozen=True)
class WriteResult:
    outcome: WriteOutcome
    version: int | None  # the version now stored: ours when written, the other writer's on a conflict
    ms: float


# KEYS[1] the session hash, KEYS[2] its tombstone.
# ARGV: expected version ("" when the writer never saw one: a new session), new version, state, meta, TTL in ms.
# A missing hash with no tombstone is written (a new session, or one Redis lost in a restart); with a tombstone
# the session was deleted. Returns {1, version} written, {0, version} conflict, {-1, ""} deleted.
_CAS = """
local current = redis.call('HGET', KEYS[1], 'version')
if current then
    if current ~= ARGV[1] then
        return {0, current}
    end
elseif redis.call('EXISTS', KEYS[2]) == 1 then
    return {-1, ''}
end
redis.call('HSET', KEYS[1], 'version', ARGV[2], 'state', ARGV[3], 'meta', ARGV[4])
redis.call('PEXPIRE', KEYS[1], ARGV[5])
return {1, ARGV[2]}
"""


class RedisStore:
    """Snapshots of sessions in Redis, with a compare-and-set on their version and an up/down state."""

    def __init__(self, url: str, ttl_s: float, timeout_s: float = 0.5, prefix: str = "gsdt:") -> None:
        self.url = url
        self.ttl_ms = max(1, int(ttl_s * 1000))
        self.prefix = prefix
        # One immediate retry on a fresh connection (a pooled connection to a Redis that restarted fails once), no
        # backoff: a frame must not wait out a dead server; the store goes DOWN and the watcher's ping brings it back.
        self.redis: Redis = Redis.from_url(
            url,
            socket_timeout=timeout_s,
            socket_connect_timeout=timeout_s,
            retry=Retry(NoBackoff(), 1),
            decode_responses=False,
        )
        self._cas = self.redis.register_script(_CAS)
        self.state = StoreStatus.DOWN  # until the first ping answers
        self.last_error: str | None = None
        self.errors = 0
        self.on_error: Any = None  # Callable[[str], None]: the metrics' counter, set by the app

    # -- keys -------------------------------------------------------------------------------------------

    def key(self, session_id: str) -> str:
        return f"{self.prefix}session:{session_id}"

    def tombstone(self, session_id: str) -> str:
        return f"{self.prefix}deleted:{session_id}"

    @property
    def up(self) -> bool:
        return self.state is StoreStatus.UP

    # -- state ------------------------------------------------------------------------------------------

    def _failed(self, op: str, exc: Exception) -> StoreUnavailable:
        self.errors += 1
        self.last_error = f"{op}: {type(exc).__name__}: {exc}"
        if self.on_error is not None:
            self.on_error(op)
        if self.state is StoreStatus.UP:
            log.warning("session store %s is unreachable (%s); serving sessions from memory", self.safe_url,
                        self.last_error)
        self.state = StoreStatus.DOWN
        return StoreUnavailable(f"the session store does not answer ({self.last_error})")

    def _check_up(self) -> None:
        if self.state is not StoreStatus.UP:
            raise StoreUnavailable(f"the session store is down ({self.last_error or 'not reached yet'})")

    @property
    def safe_url(self) -> str:
        """The URL without its password."""
        scheme, sep, rest = self.url.partition("://")
        if "@" in rest:
            rest = "***@" + rest.rsplit("@", 1)[1]
        return scheme + sep + rest

    async def ping(self) -> bool:
        """True when Redis answers; moves the state to UP or DOWN."""
        try:
            await self.redis.ping()
        except (RedisError, OSError) as exc:
            self._failed("ping", exc)
            return False
        if self.state is not StoreStatus.UP:
            # the pool's other connections may be to the server before a restart: start afresh
            await self.redis.connection_pool.disconnect()
            log.info("session store %s is up", self.safe_url)
        self.state = StoreStatus.UP
        return True

    # -- operations -------------------------------------------------------------------------------------

    async def write(self, session_id: str, expected: int | None, state: bytes, meta: bytes) -> WriteResult:
        """Compare-and-set the snapshot: written only when the stored version is ``expected`` (or there is none
        and no tombstone). Never raises: an unreachable Redis is :attr:`WriteOutcome.UNAVAILABLE`."""
        start = time.perf_counter()
        if self.state is not StoreStatus.UP:
            return WriteResult(WriteOutcome.UNAVAILABLE, None, 0.0)
        new_version = (expected or 0) + 1
        try:
            code, version = await self._cas(
                keys=[self.key(session_id), self.tombstone(session_id)],
                args=["" if expected is None else str(expected), str(new_version), state, meta, str(self.ttl_ms)],
            )
        except (RedisError, OSError) as exc:
            self._failed("write", exc)
            return WriteResult(WriteOutcome.UNAVAILABLE, None, (time.perf_counter() - start) * 1e3)
        ms = (time.perf_counter() - start) * 1e3
        code = int(code)
        if code == 1:
            return WriteResult(WriteOutcome.WRITTEN, new_version, ms)
        if code == 0:
            return WriteResult(WriteOutcome.CONFLICT, int(version), ms)
        return WriteResult(WriteOutcome.DELETED, None, ms)

    async def load(self, session_id: str) -> Snapshot | None:
        """The stored snapshot, None when there is none; raises :class:`StoreUnavailable`."""
        self._check_up()
        try:
            # decode_responses=False: keys and values are bytes (redis' annotation allows str too)
            fields = cast("dict[bytes, bytes]", await self.redis.hgetall(self.key(session_id)))
        except (RedisError, OSError) as exc:
            raise self._failed("load", exc) from exc
        if not fields or b"version" not in fields:
            return None
        return Snapshot(int(fields[b"version"]), bytes(fields[b"state"]), bytes(fields[b"meta"]))

    async def version(self, session_id: str) -> tuple[int | None, bool]:
        """(stored version or None, whether a tombstone says it was deleted); raises :class:`StoreUnavailable`."""
        self._check_up()
        try:
            async with self.redis.pipeline(transaction=False) as pipe:
                pipe.hget(self.key(session_id), "version")
                pipe.exists(self.tombstone(session_id))
                raw, tomb = await pipe.execute()
        except (RedisError, OSError) as exc:
            raise self._failed("version", exc) from exc
        return (None if raw is None else int(raw)), bool(tomb)

    async def delete(self, session_id: str) -> bool:
        """Remove the snapshot and leave a tombstone; True when there was one. Raises :class:`StoreUnavailable`."""
        self._check_up()
        try:
            async with self.redis.pipeline(transaction=True) as pipe:
                pipe.delete(self.key(session_id))
                pipe.set(self.tombstone(session_id), b"1", px=self.ttl_ms)
                removed, _ = await pipe.execute()
        except (RedisError, OSError) as exc:
            raise self._failed("delete", exc) from exc
        return bool(removed)

    async def count_owned(self, tenant: str, limit: int = 100_000) -> int:
        """How many stored sessions ``tenant`` owns, over every replica (a per-key quota's count): a SCAN of the
        session hashes, their ``meta`` read in one pipelined round trip per SCAN batch, so it costs O(stored
        sessions); it runs on session creation only. Raises :class:`StoreUnavailable`."""
        self._check_up()
        owned = seen = 0
        cursor: int | None = None
        try:
            while cursor != 0 and seen < limit:
                cursor, keys = await self.redis.scan(cursor or 0, match=f"{self.prefix}session:*", count=500)
                keys = keys[: limit - seen]
                if not keys:
                    continue
                seen += len(keys)
                async with self.redis.pipeline(transaction=False) as pipe:
                    for key in keys:
                        pipe.hget(key, "meta")
                    metas = await pipe.execute()
                for meta in metas:
                    if meta is None:
                        continue
                    try:
                        owned += json.loads(meta).get("tenant") == tenant
                    except (ValueError, AttributeError):
                        pass  # a record this version cannot read is not counted (load reports it)
        except (RedisError, OSError) as exc:
            raise self._failed("count", exc) from exc
        return owned

    async def refresh_ttl(self, session_ids: Sequence[str]) -> None:
        """Keep the snapshots of sessions that are busy here (a WebSocket attached, no frame for a while)."""
        if not session_ids or self.state is not StoreStatus.UP:
            return
        try:
            async with self.redis.pipeline(transaction=False) as pipe:
                for session_id in session_ids:
                    pipe.pexpire(self.key(session_id), self.ttl_ms)
                await pipe.execute()
        except (RedisError, OSError) as exc:
            self._failed("refresh", exc)

    async def close(self) -> None:
        await self.redis.aclose()
