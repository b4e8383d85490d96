"""The `arena` command line: every subcommand, collected in one parser.

Each subcommand lives in its module, which exposes ``register(subparsers)``. An error in an
argument or an input file exits with status 2 and one line naming what is wrong.
"""

from __future__ import annotations

import argparse
import sys

from arena import commands
from arena.campaign import command as campaign_command
from arena.campaign import figure_process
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
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:2] == ["campaign", "run"]:
        # matplotlib's import and the figure's layout overlap the parsing and the simulation
        figure_process.prestart()
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        try:
            return int(args.func(args) or 0)
        except UsageError as exc:
            print(f"arena {args.command}: error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            return 130
    finally:
        figure_process.discard()


if __name__ == "__main__":
    sys.exit(main())
