"""The ``consdecaf`` command: one face for every room of the project.

Each subcommand group lives in its own thin module under ``consdecaf/commands/`` and exposes
``register(subparsers)``. Heavy imports (torch, pybullet, the bridge) happen inside the
subcommand's handler, so ``consdecaf --help`` stays instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Module names under consdecaf.commands, in the order they appear in --help.
COMMAND_MODULES = (
    "formations",
    "bench",
    "train",
    "eval",
    "plot",
    "experiment",
    "distill",
    "sim",
    "fly",
    "agent",
    "link_relay",
)


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="consdecaf",
        description="Cons-DecAF: decentralized adaptive formation control for quadcopter swarms.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"consdecaf.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"consdecaf.commands.{name}":
                continue  # subcommand not built yet
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        result = args.func(args)
    except CliError as exc:
        print(f"consdecaf {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"consdecaf {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
