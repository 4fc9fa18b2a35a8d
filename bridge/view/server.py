"""The page server of the live view: one static page, snapshots over a WebSocket (live) or as one
JSON document (replay). MAVLink-agnostic: it serves whatever snapshots its owner gives it.

Live, it runs in the fleet's own asyncio loop. :meth:`ViewServer.observe` is the fleet's
observer: with no page connected it returns at once (nothing built, nothing serialised); with
pages connected it builds at most ``max_hz`` snapshots per wall second, each *after* the telemetry
callbacks already waiting in this loop iteration (``call_soon``), serialises it once and offers it
to every page's bounded queue. A page that reads too slowly loses its oldest frames, never holds
up the loop: sending happens in one task per page.

    GET /            the page (``page.html``, inline JS/CSS, no network beyond this server)
    GET /meta.json   {"source": "live" | "replay", "n", "formed_tol_m", ...}
    GET /frames.json replay only: {"meta", "frames": [snapshot, ...]}
    GET /ws          live only: {"type": "meta"}, {"type": "history", "frames"}, then
                     {"type": "frame", "frame"} per snapshot and {"type": "end", "summary"}
"""

from __future__ import annotations

import asyncio
import errno
import json
import logging
import time
from importlib import resources

from aiohttp import WSMsgType, web

from .snapshot import live_snapshot, record_history

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
HISTORY_BATCH = 5   #: snapshots built between yields to the loop (each well under 1 ms for 8 drones)

LOGGER = logging.getLogger(__name__)


class ViewError(Exception):
    """The page server cannot start (one line, for people)."""


def exposed_warning(host: str, port: int) -> str | None:
    """The line to print when the view listens beyond this machine, else None."""
    if host in LOCAL_HOSTS:
        return None
    return (f"warning: the view listens on {host}:{port} without authentication: anyone who can reach this "
            f"machine sees the flight (use the default 127.0.0.1 and an SSH tunnel instead)")


def check_port(host: str, port: int) -> None:
    """ViewError when ``host:port`` cannot be listened on now (in use, or not an address here)."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise ViewError(f"{host!r} is not an address of this machine ({exc.strerror})") from None
    family, kind, proto, _, addr = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # as aiohttp's listener
        try:
            s.bind(addr)
        except OSError as exc:
            raise _listen_error(host, port, exc) from None


def _listen_error(host: str, port: int, exc: OSError) -> "ViewError":
    if exc.errno == errno.EADDRINUSE:
        return ViewError(f"port {port} on {host} is in use (another view or server?): choose a free one")
    return ViewError(f"cannot listen on {host}:{port}: {exc.strerror or exc}")


def _page() -> str:
    return resources.files(__package__).joinpath("page.html").read_text(encoding="utf-8")


class _Page:
    """One connected page: its socket, its bounded queue of serialised frames, its sender task."""

    def __init__(self, ws: web.WebSocketResponse, queue_size: int):
        self.ws = ws
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=queue_size)
        self.dropped = 0
        self.task = asyncio.ensure_future(self._send())

    def offer(self, text: str) -> None:
        if self.queue.full():   # a slow page loses its oldest frame, the loop never waits for it
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(text)

    async def _send(self) -> None:
        try:
            while True:
                await self.ws.send_str(await self.queue.get())
        except (ConnectionError, RuntimeError, asyncio.CancelledError):
            pass


class ViewServer:
    """``ViewServer(host, port, meta)`` for a live flight (give :meth:`observe` to
    ``Fleet.observers``), ``ViewServer(host, port, replay=load_flight(folder))`` for a replay."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, meta: dict | None = None,
                 replay: dict | None = None, max_hz: float = 25.0, queue_size: int = 4):
        self.host, self.port = host, port
        self.replay = replay
        self.meta = dict(replay["meta"]) if replay else {"source": "live", **(meta or {})}
        self.min_interval = 1.0 / max_hz
        self.queue_size = queue_size
        self.pages: set[_Page] = set()
        self.fleet = None
        self.frames_sent = 0
        self.frames_dropped = 0
        self._last = -float("inf")
        self._pending = False
        self.failed: str | None = None
        self._runner: web.AppRunner | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{'127.0.0.1' if self.host in ('0.0.0.0', '') else host}:{self.port}/"

    async def start(self) -> None:
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/meta.json", self._meta)
        if self.replay is not None:
            app.router.add_get("/frames.json", self._frames)
        else:
            app.router.add_get("/ws", self._socket)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        try:
            await web.TCPSite(self._runner, self.host, self.port).start()
        except OSError as exc:
            await self._runner.cleanup()
            self._runner = None
            raise _listen_error(self.host, self.port, exc) from None

    async def stop(self, summary: dict | None = None) -> None:
        """Tell live pages the flight ended (they keep the last frame), then close."""
        if summary is not None:
            self._broadcast(json.dumps({"type": "end", "summary": summary}, default=str))
            for _ in range(50):   # give the sender tasks up to a second to flush the end message
                if all(p.queue.empty() for p in self.pages):
                    break
                await asyncio.sleep(0.02)
            await asyncio.sleep(0.05)
        for page in list(self.pages):
            page.task.cancel()
            await page.ws.close()
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    # -- live ---------------------------------------------------------------------------------------
    def observe(self, fleet, status: dict) -> None:
        """``Fleet.observers`` hook, called at every recorded sample inside a telemetry callback."""
        if self.fleet is None:   # the formation flight began: what the page needs of the mission
            self.fleet = fleet
            self.meta.update(n=fleet.record.n, formed_tol_m=fleet.record.formed_tol, spacing_m=fleet.record.spacing)
            self._broadcast(json.dumps({"type": "meta", "meta": self.meta}))
        if not self.pages or self._pending:
            return
        now = time.monotonic()
        if now - self._last < self.min_interval:
            return
        self._last = now
        self._pending = True
        asyncio.get_running_loop().call_soon(self._publish, fleet, dict(status))

    def _publish(self, fleet, status: dict) -> None:
        self._pending = False
        if not self.pages or self.failed:
            return
        try:
            text = json.dumps({"type": "frame", "frame": live_snapshot(fleet, status)})
        except Exception as exc:   # the view must never take the flight down
            self.failed = f"{type(exc).__name__}: {exc}"
            LOGGER.warning("view: cannot build a snapshot (%s); the page stops updating, the flight goes on",
                           self.failed)
            return
        self._broadcast(text)
        self.frames_sent += 1

    def _broadcast(self, text: str) -> None:
        for page in self.pages:
            page.offer(text)

    # -- handlers -----------------------------------------------------------------------------------
    async def _index(self, request) -> web.Response:
        return web.Response(text=_page(), content_type="text/html")

    async def _meta(self, request) -> web.Response:
        return web.json_response(self.meta)

    async def _frames(self, request) -> web.Response:
        return web.json_response(self.replay)

    async def _socket(self, request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        await ws.send_str(json.dumps({"type": "meta", "meta": self.meta}))
        if self.fleet is not None:   # set by observe, so the formation flight has begun
            batch = []
            for frame in record_history(self.fleet):
                batch.append(frame)
                if len(batch) == HISTORY_BATCH:
                    await ws.send_str(json.dumps({"type": "history", "frames": batch}))
                    batch = []
                    await asyncio.sleep(0)   # the telemetry callbacks waiting go first
            if batch:
                await ws.send_str(json.dumps({"type": "history", "frames": batch}))
        page = _Page(ws, self.queue_size)
        self.pages.add(page)
        try:
            async for msg in ws:   # the page sends nothing; this waits for it to go
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self.pages.discard(page)
            self.frames_dropped += page.dropped
            page.task.cancel()
        return ws
