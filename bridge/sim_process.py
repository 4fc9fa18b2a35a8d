"""Start ``python -m sitl_sim`` as a child process (``consdecaf fly`` without ``--connect``).

The bridge never imports the simulator: it launches it like any other SITL binary and reads its
JSON ready line (ports, origin, homes).
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time


class SimProcessError(Exception):
    pass


def _child_setup():
    """``preexec_fn``, in the child: a process group of its own, so a terminal's Ctrl-C reaches only
    ``fly`` — which lands the drones and then stops the simulator — instead of killing the
    simulator under drones still in the air; and (Linux) SIGTERM when ``fly`` dies, so a hard-killed
    ``fly`` never leaves the simulator behind."""
    os.setpgid(0, 0)
    if _PRCTL is not None:
        _PRCTL(1, int(signal.SIGTERM))   # PR_SET_PDEATHSIG


try:   # resolved here, not in the forked child
    import ctypes

    _PRCTL = ctypes.CDLL(None, use_errno=True).prctl if sys.platform.startswith("linux") else None
except (OSError, AttributeError):
    _PRCTL = None


class SimProcess:
    def __init__(self, drones: int, speedup: float, autopilot: str = "px4", base_port: int = 14580,
                 client_port: int = 14540, homes=None, signing_key: str | None = None, kills=(),
                 seed: int = 0, extra=()):
        # No ground-station stream (sitl_sim's default is 14550): several flights at once would all
        # send system ids 1..N there; add ["--gcs-port", "14550"] to ``extra`` to watch one in a GCS.
        self.cmd = [sys.executable, "-m", "sitl_sim", "--drones", str(drones), "--speedup", f"{speedup:g}",
                    "--autopilot", autopilot, "--base-port", str(base_port), "--client-port", str(client_port),
                    "--status-period", "0", "--json", "--seed", str(seed), "--gcs-port", "off", *extra]
        if homes is not None:
            # "=" form: a first home with a negative x would otherwise read as an option
            self.cmd.append("--homes=" + ";".join(f"{x:.3f},{y:.3f}" for x, y in homes))
        if signing_key:
            self.cmd += ["--signing-key", signing_key]
        for drone, at in kills:
            self.cmd += ["--kill", f"{drone}@{at:g}"]
        self.proc: subprocess.Popen | None = None
        self.ready: dict | None = None
        self.lockstep: dict | None = None   #: the simulator's lockstep counts, after stop()

    def start(self, timeout: float = 60.0) -> dict:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                     preexec_fn=_child_setup if os.name == "posix" else None)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                err = self.proc.stderr.read().strip().splitlines()
                raise SimProcessError(err[-1] if err else f"simulator exited with code {self.proc.returncode}")
            r, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                line = self.proc.stdout.readline()
                if line.startswith("{"):
                    data = json.loads(line)
                    if "ready" in data:
                        self.ready = data["ready"]
                        return self.ready
        self.stop()
        raise SimProcessError(f"simulator did not become ready within {timeout:g} s")

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        try:   # its last lines: the lockstep counts ({"lockstep": {...}})
            for line in self.proc.stdout.read().splitlines():
                if line.startswith('{"lockstep"'):
                    self.lockstep = json.loads(line)["lockstep"]
        except (OSError, ValueError):
            pass
        for f in (self.proc.stdout, self.proc.stderr):
            f.close()
        self.proc = None

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()
