"""PyBullet multi-quadcopter simulator with a PX4-style (or ArduCopter-style) MAVLink autopilot
per drone. Standalone: imports nothing from the rest of the project.

    from sitl_sim import Simulator
    with Simulator(num_drones=4, speedup=10) as sim:   # drone i: UDP 14580+i → 127.0.0.1:14540+i
        ...

Heavy modules (pybullet, numpy) load on first attribute access, so ``import sitl_sim.cli`` is cheap.
"""

__all__ = ["Simulator", "PortInUseError", "grid_homes", "GeodeticOrigin", "QuadParams", "CF2X"]


def __getattr__(name):
    if name in ("Simulator", "grid_homes"):
        from . import sim
        return getattr(sim, name)
    if name == "PortInUseError":
        from .mavlink.endpoint import PortInUseError
        return PortInUseError
    if name == "GeodeticOrigin":
        from .frames import GeodeticOrigin
        return GeodeticOrigin
    if name in ("QuadParams", "CF2X"):
        from . import params
        return getattr(params, name)
    raise AttributeError(f"module 'sitl_sim' has no attribute {name!r}")
