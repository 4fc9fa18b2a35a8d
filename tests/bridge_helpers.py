"""Shared helpers of the bridge tests: free ports, a real mosquitto broker, a tiny policy."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

MOSQUITTO = shutil.which("mosquitto") or ("/usr/sbin/mosquitto" if os.path.exists("/usr/sbin/mosquitto") else None)
MOSQUITTO_PASSWD = shutil.which("mosquitto_passwd")


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_block(n: int) -> int:
    """A base port with ``n`` consecutive free UDP ports."""
    from sitl_sim.testing import ports_free

    for _ in range(200):
        base = free_port(socket.SOCK_DGRAM)
        if base + n < 65000 and ports_free(base, n):
            return base
    raise RuntimeError("no free UDP port block")


class Broker:
    """A mosquitto on a free port with a temporary config (optionally with a password; or with
    ``users`` {name: password} in a password file made by ``mosquitto_passwd`` and an ACL file).
    ``log``: write the broker's debug log (every PUBLISH it receives, by client id) to
    ``self.log``; ``extra``: more lines of mosquitto.conf."""

    def __init__(self, tmp: Path, user: str | None = None, password: str | None = None,
                 users: dict | None = None, acl: Path | None = None, log: bool = False, extra=()):
        if MOSQUITTO is None:
            pytest.skip("mosquitto is not installed (apt-get install mosquitto; CI installs it)")
        self.port = free_port()
        self.log = tmp / "mosquitto.log" if log else None
        logging = [f"log_dest file {self.log}", "log_type all"] if log else ["log_dest none"]
        lines = [f"listener {self.port} 127.0.0.1", "persistence false", *logging,
                 "set_tcp_nodelay true"]   # as examples/mosquitto.conf
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            lines.append("user root")   # else mosquitto drops to 'mosquitto' and cannot read tmp files
        if user:
            users = {user: password}
        if users:
            if MOSQUITTO_PASSWD is None:
                pytest.skip("mosquitto_passwd is not installed")
            pw = tmp / "passwd"
            pw.write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
            subprocess.run([MOSQUITTO_PASSWD, "-U", str(pw)], check=True, capture_output=True)   # hash in place
            lines += ["allow_anonymous false", f"password_file {pw}"]
        else:
            lines += ["allow_anonymous true"]
        if acl is not None:
            lines.append(f"acl_file {acl}")
        lines += list(extra)   # e.g. a bridge to another broker
        self.conf = tmp / "mosquitto.conf"
        self.conf.write_text("\n".join(lines) + "\n")
        self.proc = None

    def start(self) -> "Broker":
        self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", self.port), 0.2).close()
                return self
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("mosquitto did not start")

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(10)
            self.proc = None

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}/test"


def tiny_policy(path: Path, delta_obs: float = 3.0) -> Path:
    """A randomly initialised (untrained) small ConsMAC policy file."""
    import torch

    from consdecaf.models import ModelConfig, build_model
    from consdecaf.policy import save_policy

    torch.manual_seed(0)
    model = build_model("consmac", 8, ModelConfig(hidden=32, message_size=16, distance_code=8))
    save_policy(path, model, "consmac", {"dt": 0.1, "delta_obs": delta_obs, "accel_limit": 0.5,
                                         "destination": [0.0, 10.0], "formed_tol": 0.15, "spacing": 1.0,
                                         "delta_safe": 0.3, "arrive_tol": 0.5}, 0.5)
    return path


def consdecaf(*args, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", "import sys; from consdecaf.cli import main; sys.exit(main())",
                           *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          cwd=Path(__file__).resolve().parent.parent)


class FlyRun:
    """``consdecaf fly`` as a child process whose progress lines are read as they come.

    Without ``--quiet`` and without a terminal, ``fly`` prints one progress line per vehicle second
    (``t=   3.0s  drones 3  HD ...``), flushed: :meth:`wait_t` uses it to cue a fault during the
    formation flight. ``start_new_session`` puts it in its own process group, so a test can send
    SIGINT to the whole group, as a terminal's Ctrl-C does."""

    def __init__(self, *args):
        import threading

        self.proc = subprocess.Popen(
            [sys.executable, "-c", "import sys; from consdecaf.cli import main; sys.exit(main())", *map(str, args)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
            cwd=Path(__file__).resolve().parent.parent, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.lines: list[str] = []
        self.err: list[str] = []
        self._cond = threading.Condition()
        self._readers = [threading.Thread(target=self._read, args=(self.proc.stdout, self.lines), daemon=True),
                         threading.Thread(target=self._read, args=(self.proc.stderr, self.err), daemon=True)]
        for t in self._readers:
            t.start()

    def _read(self, stream, into) -> None:
        for line in stream:
            with self._cond:
                into.append(line)
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    @property
    def t(self) -> float:
        """The latest progress time (vehicle s since the policy took over), -1 before any."""
        import re

        for line in reversed(self.lines):
            m = re.match(r"t=\s*(-?[\d.]+)s", line)
            if m:
                return float(m.group(1))
        return -1.0

    def wait_t(self, t: float, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.t < t:
                left = deadline - time.monotonic()
                if self.proc.poll() is not None or left <= 0:
                    self.kill()
                    raise AssertionError(f"fly did not reach t={t:g} s (rc {self.proc.returncode}):\n"
                                         + "".join(self.lines[-5:]) + "".join(self.err[-20:]))
                self._cond.wait(min(left, 0.2))

    def finish(self, timeout: float = 120.0) -> tuple[int, str, str]:
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise
        for t in self._readers:
            t.join(5)
        return rc, "".join(self.lines), "".join(self.err)

    def signal(self, sig) -> None:
        os.killpg(self.proc.pid, sig)

    def kill(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, 9)
            except ProcessLookupError:
                pass
            self.proc.wait(10)


class UdpProxy:
    """A man in the middle between one simulated drone and its bridge client, in a thread.

    The drone sends telemetry to ``listen_port`` (the simulator's client port for it); the proxy
    forwards it to the bridge at ``bridge_port`` and the bridge's replies back to the drone. Its
    ``mode`` changes on cue:

    * ``"forward"`` — pass everything through;
    * ``"mixed"`` — pass everything through, and after every telemetry datagram inject garbage
      (random bytes, a truncated copy of the frame, the frame with flipped bytes, a frame with
      trailing junk);
    * ``"garbage"`` — replace every telemetry datagram by garbage (the drone "answers garbage");
    * ``"silent"`` — forward nothing either way (a reboot, a dead radio).
    """

    def __init__(self, listen_port: int, bridge_port: int, seed: int = 0):
        import random
        import threading

        self.mode = "forward"
        self.rng = random.Random(seed)
        self.injected = self.forwarded = 0
        self.returned = 0   #: datagrams the bridge side sent towards the drone
        self.outside = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.outside.bind(("127.0.0.1", listen_port))
        self.inside = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.inside.bind(("127.0.0.1", 0))
        self.bridge = ("127.0.0.1", bridge_port)
        self.drone = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _garbage(self, frame: bytes) -> list[bytes]:
        r = self.rng
        flipped = bytearray(frame)
        for _ in range(3):
            if flipped:
                flipped[r.randrange(len(flipped))] ^= 0xFF
        return [bytes(r.getrandbits(8) for _ in range(r.randrange(1, 300))),
                frame[:r.randrange(1, max(2, len(frame)))],
                bytes(flipped),
                frame + bytes(r.getrandbits(8) for _ in range(r.randrange(1, 40))),
                b"\xfd" + bytes(r.getrandbits(8) for _ in range(r.randrange(0, 20)))]   # a v2 start byte, then junk

    def _run(self) -> None:
        import selectors

        sel = selectors.DefaultSelector()
        sel.register(self.outside, selectors.EVENT_READ)
        sel.register(self.inside, selectors.EVENT_READ)
        while not self._stop.is_set():
            for key, _ in sel.select(0.1):
                try:
                    data, addr = key.fileobj.recvfrom(65535)
                except OSError:   # ICMP port unreachable from an earlier send
                    continue
                mode = self.mode
                if mode == "silent":
                    continue
                try:
                    if key.fileobj is self.outside:   # drone → bridge
                        self.drone = addr
                        if mode == "garbage":
                            out = self._garbage(data)
                        else:
                            out = [data] + (self._garbage(data) if mode == "mixed" else [])
                        for d in out:
                            self.inside.sendto(d, self.bridge)
                        self.injected += len(out) - (mode != "garbage")
                        self.forwarded += mode != "garbage"
                    else:                             # bridge → drone
                        self.returned += 1
                        if self.drone is not None:
                            self.outside.sendto(data, self.drone)
                except OSError:
                    pass
        sel.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.outside.close()
        self.inside.close()


def free_tcp_block(n: int, step: int = 10) -> int:
    """A base port with ``base + step·i`` free for TCP for i < n (ArduPilot SITL's 5760 + 10·i)."""
    for _ in range(200):
        base = free_port()
        if base + step * n >= 65000:
            continue
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + step * i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free TCP port block")


class MavlinkResponder:
    """A tiny ArduCopter-like vehicle on any byte stream, in a thread: real pymavlink frames.

    It sends HEARTBEAT (ArduPilot, system 1, component 1) at 1 Hz and, like ArduCopter with its
    default SRx_ rates of 0, GLOBAL_POSITION_INT only once a client asked for it — by
    SET_MESSAGE_INTERVAL (answered ``interval_result``) or REQUEST_DATA_STREAM — at the asked rate
    (never with ``streams=False``).
    Every COMMAND_LONG gets a COMMAND_ACK. Each outgoing frame is written in two pieces, so a
    reader that parsed every read on its own (as a UDP reader may) would lose them all.
    ``read(n)`` / ``write(bytes)`` / ``fileno()`` are the stream's."""

    def __init__(self, read, write, fileno, interval_result: int = 0, position=(47.3977, 8.5456, 490.0),
                 streams: bool = True):
        import threading

        from pymavlink.dialects.v20 import common as mavlink

        self.m = mavlink
        self.read, self.write, self.fileno = read, write, fileno
        self.interval_result = interval_result
        self.streams = streams          # False: answers every request, streams nothing all the same
        self.lat, self.lon, self.alt = position
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True
        self.position_hz = 0.0
        self.requests: list[tuple] = []     # ("SET_MESSAGE_INTERVAL", msgid, interval_us) / ("REQUEST_DATA_STREAM", ...)
        self.commands: list[int] = []
        self.received: set[str] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    # pymavlink writes packed frames here
    def _put(self, buf: bytes) -> None:
        half = max(1, len(buf) // 2)
        try:
            self.write(buf[:half])
            time.sleep(0.001)
            self.write(buf[half:])
        except OSError:
            pass

    def _run(self) -> None:
        import select

        m = self.m
        next_hb = next_pos = 0.0
        t0 = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 1.0
                self._put(m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                      m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0,
                                                      m.MAV_STATE_STANDBY, 3).pack(self.mav))
            if self.streams and self.position_hz > 0 and now >= next_pos:
                next_pos = now + 1.0 / self.position_hz
                self._put(m.MAVLink_global_position_int_message(
                    int((now - t0) * 1000), int(self.lat * 1e7), int(self.lon * 1e7), int(self.alt * 1000),
                    2000, 0, 0, 0, 0).pack(self.mav))
            try:
                ready, _, _ = select.select([self.fileno()], [], [], 0.005)
                data = self.read(4096) if ready else b""
            except OSError:
                return
            for msg in self.rx.parse_buffer(data) or []:
                self._handle(msg)

    def _handle(self, msg) -> None:
        m = self.m
        kind = msg.get_type()
        self.received.add(kind)
        if kind == "COMMAND_LONG":
            self.commands.append(msg.command)
            result = m.MAV_RESULT_ACCEPTED
            if msg.command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.requests.append(("SET_MESSAGE_INTERVAL", int(msg.param1), msg.param2))
                result = self.interval_result
                if result == m.MAV_RESULT_ACCEPTED and int(msg.param1) == m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
                    self.position_hz = 1e6 / msg.param2
            self._put(m.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                    msg.get_srcComponent()).pack(self.mav))
        elif kind == "REQUEST_DATA_STREAM":
            self.requests.append(("REQUEST_DATA_STREAM", msg.req_stream_id, msg.req_message_rate))
            if msg.req_stream_id == m.MAV_DATA_STREAM_POSITION and msg.start_stop:
                self.position_hz = float(msg.req_message_rate)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)


ROOT = Path(__file__).resolve().parent.parent
ARDUPILOT_SITL = os.environ.get("ARDUPILOT_SITL") or str(ROOT.parent / "shared" / "ardupilot-sitl" / "arducopter")
ARDUPILOT_HOME = (-35.363261, 149.165230, 584.0)   # ArduPilot's default SITL site


class ArduCopterSitl:
    """``n`` real ArduCopter SITL instances (``$ARDUPILOT_SITL``, default ../shared/ardupilot-sitl/
    arducopter), with default parameters but ARMING_CHECK 0, each serving MAVLink on TCP
    5760 + 10·I. Instance numbers I start at a free offset, so runs beside other SITLs do not clash;
    homes are ArduPilot's default site shifted east by ``spacing`` metres per instance. ``speedup``:
    SITL's own (vehicle seconds per wall second; below 1 a loaded machine keeps up more easily)."""

    def __init__(self, tmp: Path, n: int, spacing: float = 1.5, speedup: float = 1.0):
        import math

        if not os.access(ARDUPILOT_SITL, os.X_OK):
            pytest.skip(f"no ArduCopter SITL binary at {ARDUPILOT_SITL} (set ARDUPILOT_SITL to 'arducopter')")
        self.n, self.tmp, self.speedup = n, tmp, speedup
        self.offset = next(k for k in range(40, 400, n) if all(
            _tcp_free(5760 + 10 * (k + i) + d) for i in range(n) for d in (0, 2, 3)))
        lat, lon, alt = ARDUPILOT_HOME
        m_lon = 111319.4908 * math.cos(math.radians(lat))
        self.homes = [(lat, lon + spacing * i / m_lon, alt) for i in range(n)]
        parm = Path(ARDUPILOT_SITL).with_name("copter.parm")
        (tmp / "base.parm").write_text("ARMING_CHECK 0\n")
        self.defaults = ",".join(str(p) for p in ([parm] if parm.exists() else []) + [tmp / "base.parm"])
        self.procs: list[subprocess.Popen] = []

    @property
    def urls(self) -> list[str]:
        return [f"tcp:127.0.0.1:{5760 + 10 * (self.offset + i)}" for i in range(self.n)]

    def start(self) -> "ArduCopterSitl":
        for i, (lat, lon, alt) in enumerate(self.homes):
            d = self.tmp / f"sitl{i}"
            d.mkdir(exist_ok=True)
            self.procs.append(subprocess.Popen(
                [ARDUPILOT_SITL, "--model", "quad", "--speedup", f"{self.speedup:g}", "-I", str(self.offset + i),
                 "--home", f"{lat:.8f},{lon:.8f},{alt},0", "--defaults", self.defaults, "--serial0", "tcp:0"],
                cwd=d, stdout=(d / "out.log").open("w"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL))
        return self

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.procs = []


def _tcp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("0.0.0.0", port))
            return True
        except OSError:
            return False
