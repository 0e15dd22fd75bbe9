"""The ``gsdt`` command line: one sub-command per module in ``service.commands``."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from gsdt_core import __version__
from service.memory import keep_freed_memory

# Sub-command modules, each with ``add_parser(subparsers)`` and ``run(args) -> int``.
COMMANDS = ("info", "track", "eval", "train", "tune", "serve", "stream", "bench", "quantize", "prior")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gsdt",
        description="Online multi-object tracking with GSDT (joint detection and tracking with graph neural networks).",
    )
    parser.add_argument("--version", action="version", version=f"gsdt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"service.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"service.commands.{name}":
                continue  # command not part of this build
            raise
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    # the same allocator settings as the service, so that figures compare; training's blocks too (service.memory)
    keep_freed_memory(large_blocks=getattr(args, "large_allocations", False))
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (FileNotFoundError, ValueError) as exc:
        print(f"gsdt {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
