"""The flags of a live source (a stream URL or a camera) that ``gsdt track`` and ``gsdt stream`` share:
``--realtime`` (the newest frame, not every one) and ``--reconnect [S]`` (open it again when it stops delivering)."""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from gsdt_core.io.sources import SourceKind


def _seconds(text: str) -> float:
    """``--reconnect S``: a number of seconds, 0 or more."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected 0 or more seconds, got {text}")
    return value


def add_live_flags(p: argparse.ArgumentParser, what: str) -> None:
    """``--realtime`` and ``--reconnect [S]``; ``what`` is what the command does with a frame ("track")."""
    p.add_argument("--realtime", action="store_true",
                   help=f"stream/camera: {what} the newest frame, skipping those that came while the last was "
                   "being tracked (keeps up with a source faster than the tracker; rows keep the received frame "
                   "numbers, with gaps)")
    p.add_argument("--reconnect", type=_seconds, nargs="?", const=math.inf, default=0.0, metavar="S",
                   help="stream/camera: when it stops delivering frames (a network drop, a camera reboot), open it "
                   "again, for up to S seconds (no S: for as long as it takes); frame numbers go on (default: the "
                   "run ends there)")


def check_live_flags(args: argparse.Namespace, source: object, kind: SourceKind) -> None:
    """ValueError for ``--realtime`` or ``--reconnect`` with a source that is not a stream or a camera."""
    if args.realtime and not kind.live:
        raise ValueError(f"--realtime is for streams and cameras; {source} is {kind.described}, whose frames are "
                         "all tracked")
    if args.reconnect and not kind.live:
        raise ValueError(f"--reconnect is for streams and cameras; {source} is {kind.described}, which has an end "
                         "(and would start over if opened again)")


def say_on_stderr(command: str) -> Callable[[str], None]:
    """A function that writes ``"<command>: <message>"`` on stderr while a run goes on (above a progress bar)."""

    def say(message: str) -> None:
        from tqdm import tqdm

        tqdm.write(f"{command}: {message}", file=sys.stderr)

    return say


def reconnected(count: int) -> str:
    """``"; reconnected 2 times (--reconnect)"`` for the end-of-run line, "" for none."""
    return f"; reconnected {count} time{'s' if count != 1 else ''} (--reconnect)" if count else ""


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_ctrl_c() -> Iterator[None]:
    """Inside the block SIGTERM (docker stop, systemd, kill) stops the way Ctrl-C does (KeyboardInterrupt), so
    that the files are closed whole; in the main thread only (elsewhere signals cannot be handled)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
