"""The `arena` command line: every subcommand, collected in one parser.

Each subcommand lives in its module, which exposes ``register(subparsers)``. An error in an
argument or an input file exits with status 2 and one line naming what is wrong.
"""

from __future__ import annotations

import argparse
import sys

from arena import commands
from arena.campaign import command as campaign_command
from channels.args import UsageError
from dashboard import command as dashboard_command

COMMAND_MODULES = (campaign_command, commands, dashboard_command)
"""Modules that register subcommands, in the order they appear in --help."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="arena", description="zenoh-arena: a simulated Flying Machine Arena"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for mod in COMMAND_MODULES:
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
    sys.exit(main())
