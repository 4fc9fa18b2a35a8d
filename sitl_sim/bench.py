"""``consdecaf bench sim``: real-time factor of each layer of the simulator, measured side by side.

Layers, each on the same N bodies at 240 Hz, hovering at 2 m:
  raw        PyBullet alone: per body read state + apply a constant force and torque, step;
  autopilot  physics with motor lag + the vectorized autopilot (no MAVLink);
  mavlink    the full simulator with telemetry at default rates to a client process that
             binds the client ports (14540+i) and reads and discards everything.
Real-time factor = simulated seconds / wall seconds, the median over ``repeats`` runs.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time

import pybullet as p

from .testing import free_port_bases, ports_free, take_off

READER = r"""
import select, socket, sys
base, n = int(sys.argv[1]), int(sys.argv[2])
socks = []
for i in range(n):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", base + i))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20); s.setblocking(False); socks.append(s)
print("ready", flush=True)
count = nbytes = 0
while True:
    r, _, _ = select.select(socks + [sys.stdin], [], [], 1.0)
    if sys.stdin in r:
        break
    for s in r:
        while True:
            try:
                d = s.recv(65535)
            except BlockingIOError:
                break
            count += 1; nbytes += len(d)
print(count, nbytes, flush=True)
"""


def _free_bases(n: int) -> tuple[int, int]:
    """The simulator's default ports (``cli.vehicle_base``) when free, else any free pair of ranges."""
    from .cli import PX4_CLIENT_BASE, vehicle_base

    vehicle = vehicle_base(PX4_CLIENT_BASE, n)
    if ports_free(PX4_CLIENT_BASE, n) and ports_free(vehicle, n):
        return vehicle, PX4_CLIENT_BASE
    return free_port_bases(n)


def _hovering(n: int, vehicle_base: int, client_base: int):
    from .sim import Simulator

    sim = Simulator(num_drones=n, speedup=0, vehicle_base=vehicle_base, client_base=client_base,
                    client_host="127.0.0.1", bind_host="127.0.0.1")
    take_off(sim, 2.0, settle_s=4.0)
    return sim


def bench_raw(n: int, seconds: float, sim) -> float:
    """PyBullet alone on the same bodies as ``sim`` (two reads, two applies per body, one step)."""
    ph = sim.physics
    cid, bodies = ph.client, ph.bodies
    state = [p.saveState(physicsClientId=cid)]
    hover = (0.0, 0.0, ph.params.weight)
    zero = (0.0, 0.0, 0.0)
    steps = int(seconds / ph.dt)
    t0 = time.perf_counter()
    for _ in range(steps):
        for b in bodies:
            p.getBasePositionAndOrientation(b, physicsClientId=cid)
            p.getBaseVelocity(b, physicsClientId=cid)
            p.applyExternalForce(b, -1, hover, zero, p.LINK_FRAME, physicsClientId=cid)
            p.applyExternalTorque(b, -1, zero, p.LINK_FRAME, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
    wall = time.perf_counter() - t0
    p.restoreState(state[0], physicsClientId=cid)
    ph.read_state()
    return seconds / wall


def bench_autopilot(seconds: float, sim) -> float:
    """Physics + autopilot with the simulator's own rates, no MAVLink."""
    ph, ap = sim.physics, sim.autopilot
    dt = ph.dt * sim.substeps
    ticks = int(seconds / dt)
    t0 = time.perf_counter()
    for k in range(ticks):
        ph.rpm_cmd = ap.control(dt, ph.pos, ph.vel, ph.rot, ph.omega_body)
        ph.step(sim.substeps)
        if k % sim.io_every == 0:
            if k % (sim.io_every * sim.supervise_every) == 0:
                ap.supervise(ph.time, ph.pos, ph.vel)
            ph.count_contacts()
    return seconds / (time.perf_counter() - t0)


def bench_mavlink(seconds: float, sim) -> float:
    t0 = time.perf_counter()
    sim.run_for(seconds)
    return seconds / (time.perf_counter() - t0)


def bench_grounded(n: int, seconds: float, park: bool) -> float:
    """The whole simulator (MAVLink included, nobody listening) with ``n`` disarmed drones on the
    ground, as before take-off or after drop-outs: parked (the default) or not."""
    from .physics import PhysicsOptions
    from .sim import Simulator

    vehicle_base, client_base = _free_bases(n)
    sim = Simulator(num_drones=n, speedup=0, vehicle_base=vehicle_base, client_base=client_base,
                    client_host="127.0.0.1", bind_host="127.0.0.1", gcs_port=None,
                    physics_options=PhysicsOptions(park=park))
    try:
        sim.run_for(1.0)   # settle
        t0 = time.perf_counter()
        sim.run_for(seconds)
        return seconds / (time.perf_counter() - t0)
    finally:
        sim.close()


def measure_sim(n: int, seconds: float, repeats: int = 3) -> dict:
    """Real-time factors of ``n`` hovering drones, each layer ``repeats`` times (medians)."""
    vehicle_base, client_base = _free_bases(n)
    reader = subprocess.Popen([sys.executable, "-c", READER, str(client_base), str(n)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    reader.stdout.readline()
    sim = _hovering(n, vehicle_base, client_base)
    try:
        raw = [bench_raw(n, seconds, sim) for _ in range(repeats)]
        auto = [bench_autopilot(seconds, sim) for _ in range(repeats)]
        sent0 = sum(e.mav.total_packets_sent for e in sim.endpoints)
        full = [bench_mavlink(seconds, sim) for _ in range(repeats)]
        sent = sum(e.mav.total_packets_sent for e in sim.endpoints) - sent0
        flying = int((sim.physics.pos[:, 2] > 1.5).sum())
    finally:
        sim.close()
        out, _ = reader.communicate("stop\n", timeout=10)
    datagrams, nbytes = (int(v) for v in out.split())
    row = {"drones": n, "physics_hz": 240, "sim_seconds": seconds, "repeats": repeats,
           "rtf_raw_pybullet": statistics.median(raw), "rtf_autopilot": statistics.median(auto),
           "rtf_mavlink": statistics.median(full), "rtf_mavlink_runs": full,
           "mavlink_msgs_per_sim_s": sent / (seconds * repeats),
           "client_datagrams": datagrams, "client_bytes": nbytes, "drones_flying": flying,
           "ports": {"vehicle_base": vehicle_base, "client_base": client_base}}
    parked = [bench_grounded(n, seconds, True) for _ in range(repeats)]
    unparked = [bench_grounded(n, seconds, False) for _ in range(repeats)]
    row["rtf_grounded_parked"], row["rtf_grounded_unparked"] = statistics.median(parked), statistics.median(unparked)
    row["grounded_parked_over_unparked"] = row["rtf_grounded_parked"] / row["rtf_grounded_unparked"]
    row["autopilot_over_raw"] = row["rtf_autopilot"] / row["rtf_raw_pybullet"]
    row["mavlink_over_autopilot"] = row["rtf_mavlink"] / row["rtf_autopilot"]
    row["mavlink_over_raw"] = row["rtf_mavlink"] / row["rtf_raw_pybullet"]
    return row


def bench_sim(args) -> int:
    seconds = float(args.seconds)
    repeats = 3
    rows = [measure_sim(n, seconds, repeats) for n in args.drones]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"sitl_sim real-time factor (sim s / wall s, median of {repeats}, {seconds:g} sim s each, 240 Hz physics)")
    print(f"{'drones':>6} {'raw pybullet':>13} {'+autopilot':>11} {'+mavlink':>9} "
          f"{'ap/raw':>7} {'mav/ap':>7} {'mav/raw':>8} {'msgs/sim-s':>10} {'rx datagrams':>12}")
    for r in rows:
        print(f"{r['drones']:>6} {r['rtf_raw_pybullet']:>12.1f}x {r['rtf_autopilot']:>10.1f}x "
              f"{r['rtf_mavlink']:>8.1f}x {r['autopilot_over_raw']:>7.2f} {r['mavlink_over_autopilot']:>7.2f} "
              f"{r['mavlink_over_raw']:>8.2f} {r['mavlink_msgs_per_sim_s']:>10.0f} {r['client_datagrams']:>12}")
    print("on the ground, disarmed (before take-off, after drop-outs), the whole simulator:")
    for r in rows:
        print(f"{r['drones']:>6} drones: parked {r['rtf_grounded_parked']:.1f}x, not parked "
              f"{r['rtf_grounded_unparked']:.1f}x: {r['grounded_parked_over_unparked']:.1f} times faster")
    print("targets (issue 5): >= 25x for 8 drones, >= 6x for 32 drones with MAVLink streaming")
    return 0
