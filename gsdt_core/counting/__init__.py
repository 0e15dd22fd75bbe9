"""Counting on a stream's tracks: lines crossed (both ways) and zones entered, exited and occupied.

Pure Python on the tracker's output boxes (original frame pixels); never imports the network. One
:class:`StreamCounters` per stream, its state in the stream's snapshot, so counts survive a replica."""

from gsdt_core.counting.counter import Counter, CounterTotals, CountEvent, Crossing
from gsdt_core.counting.counters import StreamCounters
from gsdt_core.counting.geometry import Anchor
from gsdt_core.counting.spec import (
    DEFAULT_MARGIN,
    MAX_COUNTERS,
    MAX_ZONE_POINTS,
    CounterKind,
    CounterSpec,
    check_counters,
)

__all__ = [
    "DEFAULT_MARGIN",
    "MAX_COUNTERS",
    "MAX_ZONE_POINTS",
    "Anchor",
    "CountEvent",
    "Counter",
    "CounterKind",
    "CounterSpec",
    "CounterTotals",
    "Crossing",
    "StreamCounters",
    "check_counters",
]
