"""``consdecaf bench fly``: per-decision latency of the bridge and missed control deadlines.

For each fleet size N the simulator runs N drones in a child process at ``--speedup`` and the
fleet flies the formation (no drop-outs) for ``--seconds`` of vehicle time. Latency is measured
per decision from the arrival of the telemetry datagram to the setpoint leaving the socket; a
deadline is missed when a decision takes longer than one control period in wall time
(``dt / speedup``) or a whole period is skipped. The baseline, measured in the same run, is the
policy's bare ``step`` (observation build + forward) for one drone: the ratio says how much the
bridge adds around the network.
"""

from __future__ import annotations

import asyncio
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _policy_path(args, tmp: Path):
    if args.policy:
        from consdecaf.controllers import is_classical

        return args.policy if is_classical(args.policy) else Path(args.policy)
    from consdecaf.models import ModelConfig, build_model
    from consdecaf.policy import PolicyError, bundled_policy_path, save_policy

    try:
        return bundled_policy_path()
    except PolicyError:
        pass  # nothing bundled yet: time an untrained full-size ConsMAC

    path = tmp / "untrained_consmac.pt"
    save_policy(path, build_model("consmac", 8, ModelConfig()), "consmac",
                {"dt": 0.1, "delta_obs": 3.0, "accel_limit": 0.5, "destination": [0.0, 10.0]}, 0.5)
    return path


def _bare_step_ms(policy, repeats: int = 300) -> float:
    rng = np.random.default_rng(0)
    nbr = rng.uniform(-1, 1, (4, 2))
    msgs = np.zeros((4, policy.message_size), np.float32) if policy.message_size else None
    for _ in range(20):
        policy.step(np.zeros(2), np.zeros(2), nbr, np.zeros((4, 2)), msgs, (0.0, 10.0))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        policy.step(np.zeros(2), np.zeros(2), nbr, np.zeros((4, 2)), msgs, (0.0, 10.0))
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def _schedstat(pid="self"):
    """``(on-CPU s, waiting-to-run s)`` of a process so far (Linux ``/proc/PID/schedstat``), or None."""
    try:
        run_ns, wait_ns, _ = open(f"/proc/{pid}/schedstat").read().split()
    except (OSError, ValueError):
        return None
    return int(run_ns) * 1e-9, int(wait_ns) * 1e-9


class _CpuShare:
    """A fleet observer: wall time, and the bridge's and the simulator's time on a CPU and waiting
    for one (runnable, not running), from the first recorded sample of the formation flight to the
    last: what bounds the latency on a shared machine."""

    def __init__(self, sim_pid: int):
        self.sim_pid, self.first, self.last = sim_pid, None, None

    def __call__(self, fleet, status) -> None:
        snap = (time.perf_counter(), _schedstat(), _schedstat(self.sim_pid), float(status["t_rel"]))
        self.first = self.first or snap
        self.last = snap

    def shares(self) -> dict:
        if self.first is None or self.last is None or self.last[0] <= self.first[0]:
            return {}
        wall = self.last[0] - self.first[0]
        vehicle = self.last[3] - self.first[3]
        out = {"flight_wall_s": round(wall, 2), "flight_vehicle_s": round(vehicle, 2)}
        for k, name in ((1, "bridge"), (2, "sim")):
            if self.first[k] is not None and self.last[k] is not None:
                cpu = self.last[k][0] - self.first[k][0]
                out[f"{name}_cpu"] = round(cpu / wall, 3)
                out[f"{name}_waiting"] = round((self.last[k][1] - self.first[k][1]) / wall, 3)
                # CPU seconds per vehicle second: the cores it takes to keep 1x (x speedup for K x);
                # a starved bridge skips samples (it decides on the newest), so this is a floor
                out[f"{name}_cpu_per_vehicle_s"] = round(cpu / vehicle, 3) if vehicle > 0 else None
        return out


def measure_fly(path, n: int, speedup: float, seconds: float, base_port: int, client_port: int,
                bare_ms: float | None = None, batch: bool = True) -> dict:
    """Fly ``n`` simulated drones with the policy at ``path`` for ``seconds`` of formation flight
    (free-running at ``speedup``, no drop-outs): per-decision latency and missed deadlines.
    ``batch``: the decisions of a loop turn in one forward (``bridge.batch``), else each alone."""
    from consdecaf.policy import load_policy
    from .fleet import MissionConfig
    from .frames import GeodeticOrigin
    from .mission import fly
    from .sim_process import SimProcess

    sim = SimProcess(n, speedup, base_port=base_port, client_port=client_port)
    sim.start()
    try:
        urls = [f"udpin:0.0.0.0:{e['client_port']}" for e in sim.ready["endpoints"]]
        mission = MissionConfig(drop_every=0, max_time_s=seconds, connect_timeout=20,
                                takeoff_timeout=60, land_timeout=60)
        base = load_policy(path, fleet=n)
        share = _CpuShare(sim.proc.pid)
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
        summary, fleet = asyncio.run(fly(base.twin, urls, speedup=speedup, mission=mission, batch=batch,
                                         origin=GeodeticOrigin(*sim.ready["origin"]), observers=[share]))
    finally:
        sim.stop()
    lat = np.array([x for a in fleet.agents for x in a.latencies]) * 1e3
    batches = summary["decision_batches"]
    return {"drones": n, "speedup": speedup, "decisions": int(lat.size), "batched": batch,
            "expected_decisions": int(round(n * seconds / fleet.dt)),
            "decisions_per_forward": round(batches["decisions"] / batches["forwards"], 1)
            if batches and batches["forwards"] else 1.0,
            "failsafes": len(summary["failsafes"]),
            "load_1min": None if load is None else round(load, 2), **share.shares(),
            "p50_ms": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
            "p99_ms": round(float(np.percentile(lat, 99)), 3) if lat.size else None,
            "missed_deadlines": int(sum(a.missed for a in fleet.agents)),
            "deadline_ms": round(1e3 * fleet.dt / speedup, 1),
            "bare_step_ms": None if bare_ms is None else round(bare_ms, 3),
            "p50_over_bare": round(float(np.percentile(lat, 50)) / bare_ms, 2) if lat.size and bare_ms else None}


def _cores(row: dict, speedup: float) -> str:
    b, s = row.get("bridge_cpu_per_vehicle_s"), row.get("sim_cpu_per_vehicle_s")
    return "-" if b is None or s is None else f"{b * speedup:.2f}+{s * speedup:.2f}"


SCHEDULES = {"batched": True, "per-drone": False}


def bench_fly(args) -> int:
    import torch

    from consdecaf.policy import load_policy

    torch.set_num_threads(1)
    schedules = list(SCHEDULES) if args.schedule == "both" else [args.schedule]
    with tempfile.TemporaryDirectory() as tmp:
        path = _policy_path(args, Path(tmp))
        bare = _bare_step_ms(load_policy(path))
        rows = [measure_fly(path, n, args.speedup, args.seconds, args.base_port, args.client_port, bare,
                            batch=SCHEDULES[schedule])
                for n in args.drones for schedule in schedules]
    if args.json:
        print(json.dumps({"policy": str(path), "results": rows}, indent=2))
        return 0
    name = path.name if isinstance(path, Path) else str(path)
    print(f"bench fly: policy {name}, sim speedup {args.speedup:g}, {args.seconds:g} s of formation flight; "
          "decisions: made (of a full flight's); dec/fwd: decisions per forward; cpu / wait: share of the "
          "flight's wall time the bridge (and the simulator) ran on a CPU / were ready but waited for one")
    print("cores needed: CPU seconds per vehicle second x speedup, bridge + simulator (at least: a starved "
          "bridge skips samples)")
    print(f"{'drones':>6} {'schedule':>9} {'decisions':>13} {'dec/fwd':>7} {'p50 ms':>8} {'p99 ms':>8} {'missed':>7} "
          f"{'failsafes':>9} {'deadline ms':>11} {'bare step ms':>12} {'p50/bare':>8} {'cpu/wait':>9} "
          f"{'sim cpu/wait':>12} {'load':>5}")
    for r in rows:
        made = f"{r['decisions']} ({r['expected_decisions']})"
        sched = "batched" if r["batched"] else "per-drone"
        cpu = f"{r.get('bridge_cpu', '-')}/{r.get('bridge_waiting', '-')}"
        sim_cpu = f"{r.get('sim_cpu', '-')}/{r.get('sim_waiting', '-')}"
        print(f"{r['drones']:>6} {sched:>9} {made:>13} {r['decisions_per_forward']:>7} {r['p50_ms']!s:>8} "
              f"{r['p99_ms']!s:>8} {r['missed_deadlines']:>7} {r['failsafes']:>9} {r['deadline_ms']:>11} "
              f"{r['bare_step_ms']:>12} {r['p50_over_bare']!s:>8} {cpu:>9} {sim_cpu:>12} {r['load_1min']!s:>5} "
              f"{_cores(r, args.speedup):>12}")
    sys.stdout.flush()
    return 0


async def _link_delays(url: str | None, drones: int, rate_hz: float, seconds: float) -> list[float]:
    """Delivery delays (s) of every packet on one link: ``drones`` endpoints in this process, each
    publishing every 1/rate s as a controller does (all in the same tick), all within range."""
    from .link import ChannelModel, make_link
    from .link.packet import Packet

    link = make_link(url, ChannelModel(range_m=1e3))
    from .link.relay import start_relay, stop_relay

    relay_task = await start_relay(link.config, ChannelModel(range_m=1e3)) if url else None
    delays: list[float] = []
    endpoints = []
    try:
        for i in range(drones):
            ep = link.endpoint(i)
            ep.clock = time.monotonic
            deliver = ep.deliver

            def record(packet, at=None, deliver=deliver):
                delays.append(time.monotonic() - packet.time_s)
                deliver(packet, at)

            ep.deliver = record
            await ep.start()
            endpoints.append(ep)
        msg = np.zeros(64, np.float32)
        warm = int(rate_hz)   # the first second only connects and fills the relay's table
        t0 = time.monotonic()
        for k in range(int((seconds + 1.0) * rate_hz)):
            if k == warm:
                delays.clear()
            for ep in endpoints:
                ep.publish(Packet(ep.id, k, time.monotonic(), np.zeros(3), np.zeros(3), msg))
            await asyncio.sleep(0)
            for ep in endpoints:   # a controller reads what arrived (the local link hands it over here)
                ep.neighbours(1.0)
            await asyncio.sleep(max(0.0, t0 + (k + 1) / rate_hz - time.monotonic()))
        await asyncio.sleep(2.0 / rate_hz)   # the last tick's packets
    finally:
        for ep in endpoints:
            await ep.close()
        await stop_relay(relay_task)
    return delays


def bench_link(args) -> int:
    """``consdecaf bench link``: packet delivery delay of the local link (the baseline: an
    in-process hub) and, with ``--mqtt URL``, of the MQTT link through the broker and relay."""
    from .link import LinkError

    links = [("local", None)] + ([("mqtt", args.mqtt)] if args.mqtt else [])
    period_ms = 1e3 / args.rate
    rows = []
    for name, url in links:
        try:
            d = np.array(asyncio.run(_link_delays(url, args.drones, args.rate, args.seconds))) * 1e3
        except LinkError as exc:
            print(f"bench link: {exc}", file=sys.stderr)
            return 2
        rows.append({"link": name, "drones": args.drones, "rate_hz": args.rate, "packets": int(d.size),
                     "p50_ms": round(float(np.percentile(d, 50)), 3), "p95_ms": round(float(np.percentile(d, 95)), 3),
                     "p99_ms": round(float(np.percentile(d, 99)), 3),
                     "late_fraction": round(float((d > period_ms).mean()), 4)})
    for r in rows:
        r["p95_over_period"] = round(r["p95_ms"] / period_ms, 3)
    if args.json:
        print(json.dumps({"period_ms": period_ms, "results": rows}, indent=2))
        return 0
    print(f"bench link: {args.drones} endpoints in one process, each publishing at {args.rate:g} Hz, "
          f"{args.seconds:g} s; delay = arrival - send; 'late' = over one control period ({period_ms:.0f} ms)")
    print(f"{'link':>6} {'packets':>8} {'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8} {'late':>7} {'p95/period':>10}")
    for r in rows:
        print(f"{r['link']:>6} {r['packets']:>8} {r['p50_ms']:>8} {r['p95_ms']:>8} {r['p99_ms']:>8} "
              f"{r['late_fraction']:>7.2%} {r['p95_over_period']:>10}")
    if not args.mqtt:
        print("(no --mqtt URL: the MQTT link was not measured)")
    return 0
