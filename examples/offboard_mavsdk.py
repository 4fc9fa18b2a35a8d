"""Take off, fly an offboard acceleration setpoint, land — with MAVSDK-Python 4.x (mavsdk.asyncio).

    python -m sitl_sim --drones 1 &            # or PX4 SITL
    python examples/offboard_mavsdk.py --connect udpin://0.0.0.0:14540
"""

import argparse
import asyncio

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync


async def wait_for(check, timeout: float = 30.0) -> None:
    async def loop():
        while not await check():
            await asyncio.sleep(0.05)
    await asyncio.wait_for(loop(), timeout)


async def fly(url: str, seconds: float) -> None:
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(url)
        drone = await mavsdk.first_autopilot(timeout_s=10.0)
        if drone is None:
            raise SystemExit(f"no autopilot on {url}")
        action, offboard, telemetry = ActionAsync(drone), OffboardAsync(drone), TelemetryAsync(drone)
        print("connected, system id", await drone.get_system_id())

        await action.arm()
        await action.takeoff()
        await wait_for(telemetry.in_air)
        await wait_for(lambda: _above(telemetry, 2.0))
        start = (await telemetry.position_velocity_ned()).position
        print(f"in air at {-start.down_m:.2f} m, mode {await telemetry.flight_mode()}")

        # Accelerate north; down component holds altitude (acceleration only, no damping).
        await offboard.set_acceleration_ned(AccelerationNed(0.5, 0.0, 0.0))
        await offboard.start()
        print("offboard:", await telemetry.flight_mode())
        await asyncio.sleep(seconds)
        await offboard.set_acceleration_ned(AccelerationNed(-0.5, 0.0, 0.0))
        await asyncio.sleep(seconds)
        pos = (await telemetry.position_velocity_ned()).position
        print(f"moved north {pos.north_m - start.north_m:.2f} m")
        await offboard.stop()

        await action.land()
        await wait_for(lambda: _not(telemetry.in_air), timeout=60)
        await wait_for(lambda: _not(telemetry.armed), timeout=60)
        print("landed and disarmed")


async def _above(telemetry, alt: float) -> bool:
    return -(await telemetry.position_velocity_ned()).position.down_m > alt - 0.2


async def _not(coro_fn) -> bool:
    return not await coro_fn()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", default="udpin://0.0.0.0:14540", help="MAVSDK connection URL")
    parser.add_argument("--seconds", type=float, default=2.0, help="wall seconds per acceleration phase")
    args = parser.parse_args()
    asyncio.run(fly(args.connect, args.seconds))
