"""The ``settle`` command: one sub-command per module in :mod:`services.commands`.

Each module exposes ``register(subparsers)`` which adds its parser and sets ``func``; a user
error (bad spec, unknown axis, missing file) is raised as :class:`UserError` and printed as one
line without a traceback, exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = ("demo", "run", "serve", "hal", "target", "replay", "bench")


class UserError(Exception):
    """A mistake of the caller: printed without a traceback."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="settle", description="Machine-in-the-loop controller tuning for motion stages"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"services.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"settle {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"settle {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # run as `python -m services.cli`: dispatch through the importable module, so the
    # UserError the commands raise is the class main() catches
    from services.cli import main as _main

    sys.exit(_main())
