"""Counters between the wire (``api_schemas.counters``) and the stream (``gsdt_core.counting``)."""

from __future__ import annotations

from collections.abc import Sequence

from api_schemas import ErrorKind
from api_schemas.counters import CounterCounts, CounterIn, CountEventOut
from gsdt_core.counting import CounterSpec, CounterTotals, Crossing, check_counters
from service.errors import ApiError


def counter_specs(counters: Sequence[CounterIn]) -> tuple[CounterSpec, ...]:
    """A session's counters as ``StreamOptions.counters`` takes them.

    Raises:
        ApiError: 422 ``invalid_request`` naming the counter that does not hold (a line of other than two
            points, a zone enclosing no area, two counters of one name).
    """
    try:
        return check_counters([CounterSpec.from_dict(c.model_dump(mode="json")) for c in counters])
    except ValueError as exc:
        raise ApiError(
            422,
            ErrorKind.INVALID_REQUEST,
            f"counters: {exc}",
            expected="lines of 2 distinct points and zones of 3 to 64 points enclosing an area, names unique",
            received=[f"{c.name}: {c.kind.value} of {len(c.points)} points" for c in counters],
        ) from exc


def counts_out(totals: Sequence[CounterTotals]) -> list[CounterCounts]:
    """``CounterTotals`` of a stream (``FrameResult.counts``, ``StreamCounters.totals()``) for the wire."""
    return [CounterCounts.model_validate(t.to_dict()) for t in totals]


def events_out(crossings: Sequence[Crossing]) -> list[CountEventOut]:
    """``Crossing`` records of a frame (``FrameResult.crossings``) for the wire."""
    return [CountEventOut.model_validate(c.to_dict()) for c in crossings]
