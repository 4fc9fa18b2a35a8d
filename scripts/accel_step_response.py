"""How fast the simulator's PX4-style cascade follows an acceleration command (the source of
``EnvConfig.accel_lag`` 0.15 s): one drone hovering in OFFBOARD, then a 1 m/s² step in x with the
altitude held; prints the velocity against the ideal ramp (their gap, after settling, is the lag).

    python scripts/accel_step_response.py
"""

import numpy as np

from sitl_sim import modes
from sitl_sim.bench import _free_bases, _hovering


def main() -> None:
    sim = _hovering(1, *_free_bases(1))
    ap, ph = sim.autopilot, sim.physics
    nan3, z = np.full(3, np.nan), ph.pos[0, 2]
    hold = np.array([np.nan, np.nan, z])
    ap.setpoint(0, hold, nan3, np.array([0.0, 0.0, np.nan]), 0.0)
    ap.enter(0, modes.OFFBOARD, ph.pos)
    sim.run_for(1.0)
    v0, t0 = ph.vel[0, 0], ph.time
    try:
        for k in range(30):
            ap.setpoint(0, hold, nan3, np.array([1.0, 0.0, np.nan]), 0.0)
            sim.run_for(0.05)
            if k % 4 == 3:
                t, v = ph.time - t0, ph.vel[0, 0] - v0
                print(f"t {t:.2f} s  vx {v:.3f} m/s  ideal {t:.3f}  lag {t - v:.3f} s")
    finally:
        sim.close()


if __name__ == "__main__":
    main()
