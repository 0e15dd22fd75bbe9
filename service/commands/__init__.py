"""Sub-commands of ``gsdt``; each module has ``add_parser(subparsers)`` and ``run(args) -> int``."""
