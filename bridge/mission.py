"""The whole mission from Python: N controllers, one link, one fleet, logs in one folder.

    from bridge.mission import fly
    summary = asyncio.run(fly(policy, ["udpin:0.0.0.0:14540", ...], out="runs/x", speedup=5))

``consdecaf fly`` and ``examples/fly_formation.py`` are thin wrappers around :func:`fly`.
"""

from __future__ import annotations

import json
from pathlib import Path

from .agent import Agent, AgentConfig
from .fleet import Fleet, MissionConfig
from .flightlog import FlightLog
from .frames import GeodeticOrigin
from .link import ChannelModel, LinkError, make_link
from .link.relay import start_relay, stop_relay


def make_vehicle(backend: str, url: str, origin, signing_key=None, tlog_path=None, link_id: int = 0,
                 position_rate_hz: float = 30.0):
    if backend == "pymavlink":
        from .vehicle import MavlinkVehicle
        return MavlinkVehicle(url, origin, signing_key=signing_key, tlog_path=tlog_path, link_id=link_id,
                              position_rate_hz=position_rate_hz)
    if backend == "mavsdk":
        from .mavsdk_vehicle import MavsdkVehicle
        return MavsdkVehicle(url, origin, tlog_path=tlog_path)
    raise ValueError(f"unknown backend {backend!r}: use 'pymavlink' or 'mavsdk'")


def agent_config_from_policy(policy, speedup: float, altitude: float = 2.0, destination=None) -> AgentConfig:
    env = policy.env_config
    return AgentConfig(altitude=altitude, destination=tuple(destination or env.get("destination", (0.0, 10.0))),
                       dt=float(env.get("dt", 0.1)), speedup=speedup,
                       accel_limit=float(env.get("accel_limit", 0.5)),
                       speed_limit=float(env.get("speed_limit", 2.0)))


async def fly(policy_factory, urls: list[str], out=None, speedup: float = 1.0, link_url: str | None = None,
              channel: ChannelModel | None = None, mqtt_options: dict | None = None, relay: bool = True,
              mission: MissionConfig | None = None, backend: str = "pymavlink", origin=None,
              signing_key: bytes | None = None, altitude: float = 2.0, progress=None,
              ids: list[int] | None = None) -> tuple[dict, "Fleet"]:
    """Fly the formation with one controller per URL; returns ``(summary, fleet)``.

    ``policy_factory()`` gives a fresh policy per drone (each keeps its own message state).
    ``origin`` (a GeodeticOrigin) is the geodetic point of ENU (0, 0, 0); None: the first vehicle's
    home, from its first GLOBAL_POSITION_INT."""
    out = Path(out) if out is not None else None
    policies = [policy_factory() for _ in urls]
    cfg = agent_config_from_policy(policies[0], speedup, altitude)
    env = policies[0].env_config
    channel = channel or ChannelModel(range_m=policies[0].delta_obs, time_scale=speedup)
    mission = mission or MissionConfig()
    mission.formed_tol = float(env.get("formed_tol", mission.formed_tol))
    mission.arrive_tol = float(env.get("arrive_tol", mission.arrive_tol))
    mission.delta_safe = float(env.get("delta_safe", mission.delta_safe))
    mission.spacing = float(env.get("spacing", mission.spacing))
    link = make_link(link_url, channel, **(mqtt_options or {}))
    ids = ids or list(range(len(urls)))
    relay_task = None
    if link_url and link_url.startswith(("mqtt://", "mqtts://")) and relay:
        relay_task = await start_relay(link.config, channel)
    agents, endpoints = [], []
    try:
        for k, (i, url) in enumerate(zip(ids, urls)):
            ep = link.endpoint(i)
            endpoints.append(ep)
            await ep.start()
            log = FlightLog(out / f"drone{i}.jsonl") if out else None
            vehicle = make_vehicle(backend, url, origin, signing_key, out / f"drone{i}.tlog" if out else None,
                                   link_id=k, position_rate_hz=max(10.0, 3.0 / cfg.dt))
            agents.append(Agent(i, vehicle, ep, policies[k], cfg, log))
        if origin is None:
            origin = await first_home(agents, mission.connect_timeout)
        fleet = Fleet(agents, mission, progress)
        summary = await fleet.run()
    finally:
        for ep in endpoints:
            await ep.close()
        await stop_relay(relay_task)
    lat = sorted(x for a in agents for x in a.latencies)
    ages = sorted(x for a in agents for x in a.packet_ages)
    summary["decisions"] = len(lat)
    summary["latency_p50_ms"] = _percentile_ms(lat, 0.5, 3)
    summary["latency_p99_ms"] = _percentile_ms(lat, 0.99, 3)
    summary["packet_age_p50_ms"] = _percentile_ms(ages, 0.5, 1)
    summary["packet_age_p95_ms"] = _percentile_ms(ages, 0.95, 1)
    summary["missed_deadlines"] = sum(a.missed for a in agents)
    summary["flavour"] = getattr(fleet, "flavour", None)
    summary["origin"] = [origin.lat, origin.lon, origin.alt]
    if out:
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary, fleet


async def first_home(agents, timeout: float) -> GeodeticOrigin:
    """The first vehicle's home as the origin of every vehicle's ENU frame; closes them on failure."""
    try:
        origin = GeodeticOrigin(*await agents[0].vehicle.home(timeout))
    except BaseException:
        for a in agents:
            a.close()
        raise
    for a in agents:
        a.vehicle.origin = origin
    return origin


def _percentile_ms(sorted_s: list, q: float, digits: int):
    """The q-quantile (nearest rank) of sorted seconds, in ms; None for no samples."""
    if not sorted_s:
        return None
    return round(1e3 * sorted_s[min(len(sorted_s) - 1, int(q * len(sorted_s)))], digits)


__all__ = ["fly", "MissionConfig", "ChannelModel", "LinkError"]
