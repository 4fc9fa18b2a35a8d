"""The whole mission from Python: N controllers, one link, one fleet, logs in one folder.

    from bridge.mission import fly
    summary = asyncio.run(fly(policy, ["udpin:0.0.0.0:14540", ...], out="runs/x", speedup=5))

``consdecaf fly`` and ``examples/fly_formation.py`` are thin wrappers around :func:`fly`.
"""

from __future__ import annotations

import asyncio
import itertools
import json
from pathlib import Path

from .agent import Agent, AgentConfig
from .batch import DecisionBatch
from .fleet import Fleet, MissionConfig
from .flightlog import FlightLog
from .frames import GeodeticOrigin
from .gcs import GcsForward
from .link import ChannelModel, LinkError, make_link, rollcall
from .link.auth import merge_counts
from .link.mqtt import MqttLink
from .link.packet import Packet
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


def agent_config_from_policy(policy, speedup: float, altitude: float = 2.0, destination=None,
                             lockstep: bool = False) -> AgentConfig:
    env = policy.env_config
    return AgentConfig(altitude=altitude, destination=tuple(destination or env.get("destination", (0.0, 10.0))),
                       dt=float(env.get("dt", 0.1)), speedup=speedup,
                       accel_limit=float(env.get("accel_limit", 0.5)),
                       speed_limit=float(env.get("speed_limit", 2.0)), lockstep=lockstep)


def policy_mission(env: dict, mission: MissionConfig | None = None) -> MissionConfig:
    """``mission`` (default: a fresh one) with the tolerances, collision distance, formation
    spacing and shape the policy flies (its ``env_config``): what formed and collided mean."""
    mission = mission or MissionConfig()
    mission.formed_tol = float(env.get("formed_tol", mission.formed_tol))
    mission.arrive_tol = float(env.get("arrive_tol", mission.arrive_tol))
    mission.delta_safe = float(env.get("delta_safe", mission.delta_safe))
    mission.spacing = float(env.get("spacing", mission.spacing))
    mission.shape = str(env.get("shape", mission.shape))
    return mission


async def fly(policy_factory, urls: list[str], out=None, speedup: float = 1.0, link_url: str | None = None,
              channel: ChannelModel | None = None, mqtt_options: dict | None = None, relay: bool = True,
              mission: MissionConfig | None = None, backend: str = "pymavlink", origin=None,
              signing_key: bytes | None = None, altitude: float = 2.0, progress=None,
              ids: list[int] | None = None, lockstep: bool = False, fence=None,
              notice=None, decision_delay_s: float = 0.0, link_key: bytes | None = None,
              observers=(), gcs: str | None = None, swarm: int = 0,
              roll_call_timeout_s: float = 60.0, setpoint: str = "auto",
              neighbour_timeout_s: float = 0.5, velocity_lead_s: float = 0.3,
              lockstep_timeout_s: float = 5.0, batch: bool = True) -> tuple[dict, "Fleet"]:
    """Fly the formation with one controller per URL; returns ``(summary, fleet)``.

    ``policy_factory()`` gives a fresh policy per drone (each keeps its own message state);
    twins of one policy (``Policy.twin``, one network) decide together, one batched forward per
    turn of the event loop (``bridge.batch``), free-running and unless ``batch`` is False (each
    drone's forward alone, in its telemetry callback; always in lockstep, so that a stepped
    flight stays a function of its seed);
    ``origin`` (a GeodeticOrigin) is the geodetic point of ENU (0, 0, 0); None: the first vehicle's
    home, from its first GLOBAL_POSITION_INT.
    ``lockstep``: the vehicles wait for the controllers (``consdecaf sim --lockstep``), for at most
    ``lockstep_timeout_s`` wall s (the simulator's ``--lockstep-timeout``: a drone is lost only
    after its telemetry stopped for longer);
    ``fence``: see :class:`bridge.fleet.Fleet`; ``notice(text)``: failsafe lines.
    ``link_key``: the swarm's link key (every packet signed and checked), None for an
    unauthenticated link. ``observers``: ``fn(fleet, status)`` after every recorded sample
    (:attr:`bridge.fleet.Fleet.observers`; the live view). ``gcs``: a ``udpout:HOST:PORT`` that
    gets every vehicle's frames, read-only (:mod:`bridge.gcs`). The summary counts the packets the
    relay (or local hub) and the drones rejected, per reason (``link_rejected``; the relay's lines
    also go to ``relay.log``).
    ``swarm``: the swarm has this many drones, some flown by other processes over the MQTT link:
    after take-off every drone here holds until all have announced themselves
    (:mod:`bridge.link.rollcall`, at most ``roll_call_timeout_s`` wall s), then hands over.
    ``setpoint``: ``"auto"``, ``"accel"`` or ``"velocity"`` (:class:`bridge.agent.AgentConfig`; velocity
    needs the pymavlink backend; the summary's ``setpoint`` is what was flown, ``setpoint_option``
    what was asked); ``neighbour_timeout_s``: a neighbour not heard for this long (vehicle s)
    is forgotten; ``velocity_lead_s``: :attr:`bridge.agent.AgentConfig.velocity_lead_s`."""
    if setpoint == "velocity" and backend != "pymavlink":
        raise ValueError(f"velocity setpoints need the pymavlink backend, not {backend!r}")
    out = Path(out) if out is not None else None
    policies = [policy_factory() for _ in urls]
    cfg = agent_config_from_policy(policies[0], speedup, altitude, lockstep=lockstep)
    cfg.decision_delay_s = decision_delay_s
    cfg.setpoint = setpoint
    cfg.neighbour_timeout_s = neighbour_timeout_s
    cfg.velocity_lead_s = velocity_lead_s
    cfg.lockstep_timeout_s = lockstep_timeout_s
    env = policies[0].env_config
    channel = channel or ChannelModel(range_m=policies[0].delta_obs, time_scale=speedup)
    mission = policy_mission(env, mission)
    link = make_link(link_url, channel, key=link_key, **(mqtt_options or {}))
    ids = ids or list(range(len(urls)))
    range_relay = None
    forward = await GcsForward(gcs, notice).open() if gcs else None
    if link_url and link_url.startswith(("mqtt://", "mqtts://")) and relay:
        range_relay = await start_relay(link.config, channel, key=link_key, log=_relay_log(out))
    agents, endpoints = [], []
    # not in lockstep, where a flight must be a function of its seed: a batched forward rounds a
    # row differently with the batch's size (1e-7), and which samples share a loop turn is timing
    decisions = DecisionBatch() if batch and not lockstep else None
    try:
        for k, (i, url) in enumerate(zip(ids, urls)):
            ep = link.endpoint(i)
            endpoints.append(ep)
            await ep.start()
            log = FlightLog(out / f"drone{i}.jsonl") if out else None
            vehicle = make_vehicle(backend, url, origin, signing_key, out / f"drone{i}.tlog" if out else None,
                                   link_id=k, position_rate_hz=max(10.0, 3.0 / cfg.dt))
            if forward is not None:
                vehicle.frame_taps.append(forward.tap(k))
            agents.append(Agent(i, vehicle, ep, policies[k], cfg, log, batch=decisions))
        if origin is None:
            origin = await first_home(agents, mission.connect_timeout)
        roll_call = None
        if swarm > len(agents):
            if not isinstance(link, MqttLink):
                raise LinkError(f"a swarm of {swarm} drones across processes needs the MQTT link, not {link_url!r}")

            async def roll_call():
                if notice is not None:
                    notice(f"holding until all {swarm} drones are up (roll call on {rollcall.ready_topic(link.config)})")
                await asyncio.gather(*(rollcall.roll_call(link.config, a.id, swarm, _announcement(a), link_key,
                                                          roll_call_timeout_s) for a in agents))
                if notice is not None:
                    notice(f"all {swarm} drones are up: handing over to the policy")
        fleet = Fleet(agents, mission, progress, notice=notice, fence=fence, roll_call=roll_call)
        fleet.observers.extend(observers)
        summary = await fleet.run()
    finally:
        for ep in endpoints:
            await ep.close()
        await stop_relay(range_relay)
        if forward is not None:
            forward.close()
    lat = sorted(x for a in agents for x in a.latencies)
    ages = sorted(x for a in agents for x in a.packet_ages)
    summary["decisions"] = len(lat)
    summary["latency_p50_ms"] = _percentile_ms(lat, 0.5, 3)
    summary["latency_p99_ms"] = _percentile_ms(lat, 0.99, 3)
    summary["packet_age_p50_ms"] = _percentile_ms(ages, 0.5, 1)
    summary["packet_age_p95_ms"] = _percentile_ms(ages, 0.95, 1)
    summary["missed_deadlines"] = sum(a.missed for a in agents)
    summary["late_decisions_braked"] = sum(a.late for a in agents)
    summary["decision_batches"] = None if decisions is None else {
        "forwards": decisions.batches, "decisions": decisions.decisions, "largest": decisions.largest}
    summary["failsafes"] = [{"drone": a.id, **a.failsafe} for a in agents if a.failsafe]
    summary["lockstep"] = lockstep
    summary["setpoint"] = agents[0].setpoint if agents else setpoint
    summary["setpoint_option"] = setpoint
    summary["velocity_lead_s"] = velocity_lead_s
    summary["neighbour_timeout_s"] = neighbour_timeout_s
    summary["outcome"] = fleet.outcome
    summary["fence"] = None if fleet.fence is None else fleet.fence.as_dict()
    summary["flavour"] = getattr(fleet, "flavour", None)
    summary["origin"] = [origin.lat, origin.lon, origin.alt]
    summary["link_auth"] = link_key is not None
    summary["gcs"] = None if forward is None else forward.as_dict()
    hub = range_relay.gate if range_relay is not None else getattr(link, "gate", None)
    summary["mission"] = {"destination": [float(x) for x in cfg.destination], "spacing_m": mission.spacing,
                          "shape": mission.shape,
                          "formed_tol_m": mission.formed_tol, "arrive_tol_m": mission.arrive_tol,
                          "link_range_m": channel.range_m, "dt": cfg.dt,   # what a replay draws with
                          "delta_safe_m": mission.delta_safe}              # closer counts as a collision
    summary["link_rejected"] = {"relay": None if hub is None else dict(hub.rejected),
                                "drones": merge_counts(ep.gate for ep in endpoints)}
    if out:
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary, fleet


def _announcement(agent):
    """What drone ``agent`` says in the roll call: a packet of its state now, no message."""
    seq = itertools.count()

    def packet() -> Packet:
        tel = agent.vehicle.telemetry
        return Packet(agent.id, next(seq), tel.time_s, tel.position.copy(), tel.velocity.copy(), None)

    return packet


def _relay_log(out: Path | None):
    """Where an in-process relay's lines go: ``relay.log`` in the flight's folder."""
    if out is None:
        return None

    def log(line: str) -> None:
        with open(out / "relay.log", "a") as f:
            f.write(line + "\n")

    return log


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
