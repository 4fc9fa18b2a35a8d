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
    """A mosquitto on a free port with a temporary config (optionally with a password)."""

    def __init__(self, tmp: Path, user: str | None = None, password: str | None = None):
        if MOSQUITTO is None:
            pytest.skip("mosquitto is not installed (apt-get install mosquitto; CI installs it)")
        self.port = free_port()
        lines = [f"listener {self.port} 127.0.0.1", "persistence false", "log_dest none"]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            lines.append("user root")   # else mosquitto drops to 'mosquitto' and cannot read tmp files
        if user:
            if MOSQUITTO_PASSWD is None:
                pytest.skip("mosquitto_passwd is not installed")
            pw = tmp / "passwd"
            subprocess.run([MOSQUITTO_PASSWD, "-b", "-c", str(pw), user, password], check=True,
                           capture_output=True)
            lines += ["allow_anonymous false", f"password_file {pw}"]
        else:
            lines += ["allow_anonymous true"]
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
