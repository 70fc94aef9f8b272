"""The `canopy` command: one entry point, a subcommand per module in `canopy.commands`.

Each module in `canopy/commands/` defines `register(subparsers)` that adds its parser and sets
`func=` to a callable taking the parsed args and returning an exit code. Exit codes: 0 success,
1 the job failed, 2 bad usage or bad input (with a message naming what was wrong).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys

import canopy.commands
from canopy.errors import JobFailed, UsageError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="canopy",
        description="Plan, fly and count: fruit counting with drones that fly through orchard canopies.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(canopy.commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"canopy.commands.{info.name}")
        if hasattr(module, "register"):
            module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse's refusal (exit 2, message printed) or --help: one exit path
        return int(exc.code or 0)
    logging.basicConfig(
        level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"canopy {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except JobFailed as exc:
        print(f"canopy {args.command}: failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
