"""One flight of N real ArduCopter SITL instances (``../shared/ardupilot-sitl/arducopter``, or
``$ARDUPILOT_SITL``) with default parameters but ARMING_CHECK 0, as the end-to-end test starts
them (``tests/bridge_helpers.ArduCopterSitl``: free TCP ports 5760 + 10·I, homes on a line 1.5 m
apart, SITL at ``--sitl-speedup``), flown by ``consdecaf fly`` with the remaining arguments.

    python docs/results/ardupilot_sitl/fly_real.py 5 runs/ardupilot_sitl/real_x --policy classical ...
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "tests"))
from bridge_helpers import ArduCopterSitl  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("n", type=int)
p.add_argument("out")
p.add_argument("--sitl-speedup", type=float, default=0.5)
a, fly_args = p.parse_known_args()
out = Path(a.out)
sitl = ArduCopterSitl(Path(tempfile.mkdtemp(prefix="ardupilot_sitl")), a.n, speedup=a.sitl_speedup).start()
t0 = time.time()
try:
    r = subprocess.run([sys.executable, "-m", "consdecaf.cli", "fly", "--connect", ",".join(sitl.urls),
                        "--speedup", f"{a.sitl_speedup:g}", "--connect-timeout", "120", "--out", str(out),
                        "--no-plot", "--quiet", *fly_args], capture_output=True, text=True, timeout=900, cwd=ROOT,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
finally:
    sitl.stop()
(out / "stdout.txt").write_text(r.stdout + "\n--- stderr\n" + r.stderr)
print(f"{out}: rc {r.returncode}, {time.time() - t0:.0f} s wall")
sys.exit(r.returncode)
