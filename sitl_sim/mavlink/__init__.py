"""MAVLink side of the simulator: one UDP (PX4 SITL ports) or TCP (ArduPilot SITL ports) endpoint per drone, telemetry, commands."""

from .endpoint import Endpoint, PortInUseError, TcpEndpoint

__all__ = ["Endpoint", "PortInUseError", "TcpEndpoint"]
