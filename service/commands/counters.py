"""The counting flags that ``gsdt track`` and ``gsdt stream`` share: ``--line``, ``--zone``, ``--count-anchor``,
``--count-margin`` (a stream's ``counters``)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

from gsdt_core.counting import DEFAULT_MARGIN, Anchor, CounterKind, CounterSpec, check_counters


def add_counter_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--line", action="append", default=[], metavar="NAME=X1,Y1,X2,Y2",
                   help="count the tracks crossing this line (frame pixels), both ways: 'entered' from the "
                   "left-hand side of X1,Y1 -> X2,Y2 to its right-hand side as seen on the image (a line drawn "
                   "left to right: from above it to below it), 'exited' the other way; repeatable")
    p.add_argument("--zone", action="append", default=[], metavar="NAME=X1,Y1,X2,Y2,X3,Y3[,...]",
                   help="count the tracks entering and leaving this polygon (3 to 64 corners, frame pixels) and "
                   "those inside it; repeatable")
    p.add_argument("--count-anchor", choices=[a.value for a in Anchor], default=Anchor.BOTTOM.value,
                   help="the point of a box that is counted (default bottom: the middle of its bottom edge, a "
                   "person's feet)")
    p.add_argument("--count-margin", type=float, default=DEFAULT_MARGIN, metavar="PX",
                   help=f"pixels a track must stand clear of a line or zone edge for its side to change "
                   f"(default {DEFAULT_MARGIN:g}: no count per jitter of a box standing on it)")


def _parse(text: str, kind: CounterKind, anchor: str, margin: float) -> CounterSpec:
    flag = f"--{kind.value}"
    name, sep, coords = text.partition("=")
    if not sep:
        raise ValueError(f"{flag} {text!r}: expected NAME=X1,Y1,X2,Y2{',...' if kind is CounterKind.ZONE else ''}")
    try:
        values = [float(v) for v in coords.split(",")]
    except ValueError:
        raise ValueError(f"{flag} {text!r}: the coordinates must be numbers separated by commas") from None
    if len(values) % 2:
        raise ValueError(f"{flag} {text!r}: expected pairs of coordinates x,y, got {len(values)} numbers")
    points = tuple((values[i], values[i + 1]) for i in range(0, len(values), 2))
    return CounterSpec(name.strip(), kind, points, Anchor(anchor), margin)


def counters_from_args(args: argparse.Namespace) -> tuple[CounterSpec, ...]:
    """The counters of ``--line`` / ``--zone``, in the order given (lines first); raises ValueError saying which
    flag does not hold."""
    specs = [_parse(t, CounterKind.LINE, args.count_anchor, args.count_margin) for t in args.line]
    specs += [_parse(t, CounterKind.ZONE, args.count_anchor, args.count_margin) for t in args.zone]
    return check_counters(specs)


def format_totals(totals: Sequence[Any]) -> list[str]:
    """One line per counter: ``line door: 3 entered, 1 exited`` / ``zone shop: 2 entered, 1 exited, 1 inside``
    (``CounterTotals`` or the service's ``CounterCounts``)."""
    out = []
    for t in totals:
        kind = getattr(t.kind, "value", t.kind)
        inside = f", {t.inside} inside in the last frame" if t.inside is not None else ""
        out.append(f"{kind} {t.name}: {t.entered} entered, {t.exited} exited{inside}")
    return out
