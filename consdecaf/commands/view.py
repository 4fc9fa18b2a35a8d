"""``consdecaf view RUN_DIR``: replay a recorded flight in the live view's page.

Reads what ``consdecaf fly`` wrote in ``runs/fly-<stamp>/`` (``trajectory.npz``, ``summary.json``,
``drone<i>.jsonl``) into the same snapshots the live page gets, serves the page on
``http://127.0.0.1:PORT/`` with play, pause and a scrub bar, until Ctrl-C. See docs/view.md.
"""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("view", help="replay a recorded flight (runs/fly-<stamp>/) in the browser",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", metavar="RUN_DIR", help="a flight's log folder, as `consdecaf fly` writes (runs/fly-<stamp>/)")
    p.add_argument("--port", type=int, default=8765, help="port of the page (default 8765)")
    p.add_argument("--host", default="127.0.0.1", help="address the page listens on (default 127.0.0.1, this machine only)")
    p.set_defaults(func=run)


def run(args) -> int:
    import asyncio

    from consdecaf.cli import CliError
    from bridge.view.replay import NotAFlightLog, load_flight
    from bridge.view.server import ViewError, ViewServer, exposed_warning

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
