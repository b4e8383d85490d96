"""The `arena` command line. Each subcommand lives in its own module, which exposes
``register(subparsers)``; this file only collects them, so features can be added independently.

Errors in arguments or input files exit non-zero with one line naming what is wrong.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# modules that register subcommands, in the order they appear in --help
COMMAND_MODULES = (
    "arena.campaign.command",  # arena campaign run FILE --out DIR
    "arena.commands",  # arena router | vehicle | mocap | offboard | inject | status | up
    "dashboard.command",  # arena dashboard
)


class UsageError(Exception):
    """A bad argument or input file: reported as one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="arena", description="zenoh-arena: a simulated Flying Machine Arena"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name and name.startswith(exc.name):
                continue  # that feature is not installed in this checkout
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"arena {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    # `python -m arena.cli` runs this file as __main__: use the package module so that the
    # UsageError subcommands raise is the one main() catches
    from arena import cli

    sys.exit(cli.main())
