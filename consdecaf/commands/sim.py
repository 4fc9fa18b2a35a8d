"""``consdecaf sim``: run the MAVLink quadcopter simulator (sitl_sim) in the foreground."""

from __future__ import annotations


def register(sub) -> None:
    # sitl_sim.cli imports only argparse at import time, so --help stays instant.
    from sitl_sim.cli import add_arguments

    parser = sub.add_parser("sim", help="PyBullet quadcopters that speak MAVLink like PX4 SITL")
    add_arguments(parser)
    parser.set_defaults(func=run)


def run(args) -> int:
    from consdecaf.cli import CliError
    from sitl_sim.cli import UsageError, run as run_sim

    try:
        return run_sim(args)
    except UsageError as exc:
        raise CliError(str(exc)) from None
