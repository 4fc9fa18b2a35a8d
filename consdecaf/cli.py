"""The ``consdecaf`` command: one face for every room of the project.

Each subcommand group lives in its own thin module under ``consdecaf/commands/`` and exposes
``register(subparsers)``; ``COMMANDS`` below lists them. Only the module of the subcommand being
run is imported, and heavy imports (torch, pybullet, the bridge) happen inside handlers, so
``consdecaf --help`` stays instant.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys

# Subcommand -> (module under consdecaf.commands, one-line help), in --help order. Only the module
# of the subcommand being run is imported (some build their flags from config dataclasses that
# import torch); the others appear in --help by this line alone.
COMMANDS = {
    "fly": ("fly", "fly the learned formation with simulated (or real) MAVLink drones"),
    "view": ("view", "replay a recorded flight (runs/fly-<stamp>/) in the browser"),
    "agent": ("agent", "run one drone's controller as its own process"),
    "observe": ("observe", "record a swarm's mission without controlling any drone"),
    "link-relay": ("link_relay", "forward MQTT link packets only to drones within range"),
    "sim": ("sim", "PyBullet quadcopters that speak MAVLink like PX4 SITL"),
    "train": ("train", "train a ConsMAC / baseline policy with MAPPO"),
    "eval": ("eval", "evaluate a policy file (mean return, success, time to form, ...)"),
    "distill": ("distill", "distil teachers for n = 5..8 into one student policy"),
    "experiment": ("experiment", "reproduce the paper's experiments into docs/results/"),
    "plot": ("plot", "plots of training runs"),
    "formations": ("formations", "show the target formation shapes (and plot them)"),
    "bench": ("bench", "benchmarks (printed as ratios against a baseline run alongside)"),
}


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The CLI parser; only ``command``'s module is imported and registers its full flags."""
    parser = argparse.ArgumentParser(
        prog="consdecaf",
        description="Cons-DecAF: decentralized adaptive formation control for quadcopter swarms.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        if name == command:
            module = importlib.import_module(f"consdecaf.commands.{module_name}")
            module.register(sub)
        else:
            sub.add_parser(name, help=help_text)
    return parser


def _command_of(argv: list[str]) -> str | None:
    """The subcommand named on the command line (its first word), if it is one."""
    first = next((a for a in argv if not a.startswith("-")), None)
    return first if first in COMMANDS else None


# A list of numbers that starts with a minus ("--origin -35.36,149.16,584", "--fence -3,4,10"):
# argparse takes only a lone negative number for an option's value, and reads this as an option.
_NEGATIVE_LIST = re.compile(r"^-\.?\d[\d.eE+-]*(,[-+]?\.?\d[\d.eE+-]*)+$")


def _glue_negative_lists(argv: list[str]) -> list[str]:
    """``--option -35.36,149.16,584`` → ``--option=-35.36,149.16,584``, which argparse reads as
    the option's value; no option name has a comma in it, so nothing else changes."""
    out: list[str] = []
    for arg in argv:
        if out and out[-1].startswith("--") and "=" not in out[-1] and _NEGATIVE_LIST.match(arg):
            out[-1] = f"{out[-1]}={arg}"
        else:
            out.append(arg)
    return out


def _listen_for_sigint() -> None:
    """A shell starts background children with SIGINT ignored, and the child inherits that: then
    ``kill -INT`` (or Ctrl-C reaching a script's process group) would not land a flight or stop a
    training cleanly. Every command takes SIGINT as KeyboardInterrupt, as the simulator does."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: list[str] | None = None) -> int:
    argv = _glue_negative_lists(sys.argv[1:] if argv is None else list(argv))
    parser = build_parser(_command_of(argv))
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    _listen_for_sigint()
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
    # ``python -m consdecaf.cli`` (and ``torchrun -m consdecaf.cli``): run the package's module, whose
    # CliError the commands raise, not this ``__main__`` copy of it
    from consdecaf.cli import main as package_main

    sys.exit(package_main())
