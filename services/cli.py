"""The ``settle`` command: one sub-command per module in :mod:`services.commands`.

Each module exposes ``register(subparsers)`` which adds its parser and sets ``func``; a user
error (bad spec, unknown axis, missing file) is raised as :class:`UserError` and printed as one
line without a traceback, exit code 2 (or the error's own code: 3 for a busy axis). A command with
``--json`` prints exactly one JSON document on stdout, ``{"error": ...}`` when it fails.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

COMMANDS = ("demo", "run", "serve", "hal", "target", "replay", "bench", "router", "fleet")


class UserError(Exception):
    """A mistake of the caller (or a condition they must act on): printed as one line without a
    traceback — with ``--json`` also as ``{"error": ...}`` on stdout; ``code`` the exit code."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


def version() -> str:
    """The installed distribution's version (``settle-tuner``), or ``unknown`` from a bare
    source tree."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("settle-tuner")
    except PackageNotFoundError:
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="settle", description="Machine-in-the-loop controller tuning for motion stages"
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"services.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        return _fail(args, str(exc), exc.code)
    except KeyboardInterrupt:
        return _fail(args, "interrupted", 130)


def _fail(args: argparse.Namespace, message: str, code: int) -> int:
    """One line on stderr; with ``--json`` the one JSON document on stdout is the error."""
    print(f"settle {args.command}: {message}", file=sys.stderr)
    if getattr(args, "json", False):
        print(json.dumps({"error": message}), flush=True)
    return code


if __name__ == "__main__":
    # run as `python -m services.cli`: dispatch through the importable module, so the
    # UserError the commands raise is the class main() catches
    from services.cli import main as _main

    sys.exit(_main())
