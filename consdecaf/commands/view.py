"""``consdecaf view RUN_DIR``: replay a recorded flight in the live view's page.

Reads what ``consdecaf fly`` wrote in ``runs/fly-<stamp>/`` (``trajectory.npz``, ``summary.json``,
``drone<i>.jsonl``) into the same snapshots the live page gets, serves the page on
``http://127.0.0.1:PORT/`` with play, pause and a scrub bar, until Ctrl-C. See docs/view.md.
"""
# (this module also holds ``fly``'s --view flags and the live server's start and stop)

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("view", help="replay a recorded flight (runs/fly-<stamp>/) in the browser",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", metavar="RUN_DIR", help="a flight's log folder, as `consdecaf fly` writes (runs/fly-<stamp>/)")
    p.add_argument("--port", type=int, default=8765, help="port of the page (default 8765)")
    p.add_argument("--host", default="127.0.0.1", help="address the page listens on (default 127.0.0.1, this machine only)")
    p.set_defaults(func=run)


def add_view_arguments(p) -> None:
    """``fly``'s live view flags."""
    g = p.add_argument_group("live view (docs/view.md)")
    g.add_argument("--view", action="store_true", help="serve a live page of the flight (URL printed at start)")
    g.add_argument("--view-port", type=int, default=8765, help="port of the live page (default 8765)")
    g.add_argument("--view-host", default="127.0.0.1",
                   help="address the page listens on (default 127.0.0.1, this machine only)")


def view_server(args):
    """A not yet started ViewServer for ``--view`` (None without it); CliError for a port in use."""
    from consdecaf.cli import CliError

    if not args.view:
        return None
    from bridge.view.server import ViewError, ViewServer, check_port, exposed_warning

    port_range(args.view_port, "--view-port")
    try:
        check_port(args.view_host, args.view_port)   # before the simulator starts
    except ViewError as exc:
        raise CliError(f"--view-port: {exc}") from None
    warning = exposed_warning(args.view_host, args.view_port)
    if warning:
        print(f"fly: {warning}", flush=True)
    return ViewServer(args.view_host, args.view_port)


async def fly_with_view(view, fly_coro):
    """Run ``fly_coro`` with the view's server in the same loop (serving never blocks the fleet)."""
    from consdecaf.cli import CliError
    from bridge.view.server import ViewError

    if view is None:
        return await fly_coro
    try:
        await view.start()
    except ViewError as exc:
        fly_coro.close()
        raise CliError(f"--view-port: {exc}") from None
    print(f"fly: live view at {view.url}", flush=True)
    try:
        summary, fleet = await fly_coro
    except BaseException:
        await view.stop()
        raise
    await view.stop(summary)
    return summary, fleet


def port_range(port: int, flag: str) -> None:
    from consdecaf.cli import CliError

    if not 1 <= port <= 65535:
        raise CliError(f"{flag} must be a TCP port between 1 and 65535, got {port}")


def run(args) -> int:
    import asyncio

    from consdecaf.cli import CliError
    from bridge.view.replay import NotAFlightLog, load_flight
    from bridge.view.server import ViewError, ViewServer, exposed_warning

    port_range(args.port, "--port")
    try:
        flight = load_flight(args.run)
    except NotAFlightLog as exc:
        raise CliError(str(exc)) from None
    server = ViewServer(args.host, args.port, replay=flight)

    async def serve():
        try:
            await server.start()
        except ViewError as exc:
            raise CliError(f"--port: {exc}") from None
        warning = exposed_warning(args.host, args.port)
        if warning:
            print(f"view: {warning}", flush=True)
        print(f"view: replay of {args.run} ({len(flight['frames'])} samples, "
              f"{flight['frames'][-1]['t']:.1f} s) at {server.url}  (Ctrl-C to stop)", flush=True)
        try:
            await asyncio.Event().wait()
        finally:
            await server.stop()

    try:
        asyncio.run(serve())
    except KeyboardInterrupt:
        print("view: stopped", flush=True)
    return 0
