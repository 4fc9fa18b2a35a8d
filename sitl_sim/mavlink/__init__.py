"""MAVLink side of the simulator: one UDP endpoint per drone (PX4 SITL ports), telemetry, commands."""

from .endpoint import Endpoint, PortInUseError

__all__ = ["Endpoint", "PortInUseError"]
