"""Link packet authentication: the keyed MAC, the replay window, the topic check (bridge.link.auth),
on the in-process link, and the CLI's key options."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from bridge.link import ChannelModel, Packet, make_link
from bridge.link.auth import REASONS, Gate, Sealer, parse_link_key
from bridge.link.packet import FLAG_SIGNED

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))
ROGUE = 7777.0   # the rogue's marker in the message vector: it must never reach a drone


def packet(sender, x=0.0, y=0.0, t=0.0, mark=0.0):
    return Packet(sender, 0, t, np.array([x, y, 2.0]), np.zeros(3), np.full(4, mark, np.float32))


class Clock:
    """A settable wall clock (s), so the window is tested without waiting."""

    def __init__(self, t=1.8e9):
        self.t = t

    def __call__(self):
        return self.t


def only(gate, **counts):
    """``gate.rejected`` is exactly ``counts`` (every other reason zero)."""
    assert gate.rejected == {r: counts.get(r, 0) for r in REASONS}


def test_sealed_packet_passes_and_an_unkeyed_receiver_still_reads_it():
    data = Sealer(KEY).seal(packet(3, 1.5, -2.0, t=12.25))
    assert data[5] & FLAG_SIGNED and len(data) == len(packet(3).encode()) + 24
    gate = Gate(KEY)
    p = gate.open(data, 3)
    assert p is not None and p.sender == 3 and p.time_s == 12.25
    np.testing.assert_allclose(p.position, [1.5, -2.0, 2.0])
    only(gate)
    assert Packet.decode(data).sender == 3          # a receiver without a key skips the trailer
    assert Gate(None).open(data, 3) is not None
    assert Gate(None).open(packet(3).encode(), 3) is not None   # no key anywhere: as before


def test_wrong_key_and_every_tampered_byte_are_rejected_as_bad_mac():
    data = Sealer(KEY).seal(packet(2, 1.0, 1.0))
    gate = Gate(OTHER)
    assert gate.open(data, 2) is None
    only(gate, bad_mac=1)
    gate = Gate(KEY)
    # each byte after the magic and version: flags, sender, seq, time, position, velocity,
    # message, stamp, MAC (a flipped flag bit 0 reads as unsigned, a flipped sender as a topic lie)
    tampered = 0
    for i in range(6, len(data)):
        if 6 <= i < 8:
            continue
        bad = bytearray(data)
        bad[i] ^= 0x01
        assert gate.open(bytes(bad), 2) is None, i
        tampered += 1
    only(gate, bad_mac=tampered)
    assert gate.open(data, 2) is not None   # the genuine one still passes after all that


def test_unsigned_stripped_and_malformed_packets_are_counted_by_reason():
    gate = Gate(KEY)
    sealed = Sealer(KEY).seal(packet(1))
    stripped = bytearray(sealed[:-24])
    stripped[5] &= ~FLAG_SIGNED          # the signature cut off and the flag cleared
    for data in (packet(1).encode(), bytes(stripped)):
        assert gate.open(data, 1) is None
    for data in (b"", b"hello", b"\x00" * 200, sealed[:30]):
        assert gate.open(data, 1) is None
    only(gate, unsigned=2, malformed=4)


def test_topic_must_name_the_packet_sender_key_or_not():
    for key in (KEY, None):
        gate = Gate(key)
        data = Sealer(key).seal(packet(3))
        assert gate.open(data, 7) is None     # a genuine packet of 3, sent on 7's channel
        assert gate.open(data, -1) is None    # a topic that names no drone
        only(gate, topic=2)
        assert gate.open(data, 3) is not None


def test_replay_window_rejects_replays_and_old_stamps_but_takes_jitter():
    clock = Clock()
    sealer, gate = Sealer(KEY, clock), Gate(KEY, reorder_s=1.0, clock=clock)
    sent = []
    for _ in range(5):
        clock.t += 0.1
        sent.append(sealer.seal(packet(4)))
    for d in (sent[0], sent[2], sent[1], sent[4], sent[3]):   # reordered by jitter: all new, all taken
        assert gate.open(d, 4) is not None
    for d in sent:                                            # the same bytes again
        assert gate.open(d, 4) is None
    only(gate, replayed=5)
    clock.t += 2.0
    assert gate.open(sealer.seal(packet(4)), 4) is not None   # the sender goes on
    assert gate.open(sent[4], 4) is None                      # a capture older than the window
    only(gate, replayed=5, old=1)
    # a receiver that never heard the sender (a restarted relay) takes no capture over 60 s old
    fresh = Gate(KEY, first_s=60.0, clock=clock)
    clock.t += 61.0
    assert fresh.open(sent[0], 4) is None
    only(fresh, old=1)
    # a sender that restarts (its sealer forgotten) goes on from its wall clock, which moved on
    assert gate.open(Sealer(KEY, clock).seal(packet(4)), 4) is not None


def test_a_flood_of_valid_packets_keeps_the_window_bounded_and_shut():
    from bridge.link.auth import MAX_SEEN

    clock = Clock()
    sealer, gate = Sealer(KEY, clock), Gate(KEY, clock=clock)
    sent = [sealer.seal(packet(6)) for _ in range(MAX_SEEN + 100)]   # all within one µs-second
    assert all(gate.open(d, 6) is not None for d in sent)
    assert len(gate._window[6].seen) <= MAX_SEEN
    assert all(gate.open(d, 6) is None for d in sent)   # forgotten early or not: none gets in again
    only(gate, replayed=MAX_SEEN, old=100)


def test_stamps_increase_even_when_the_wall_clock_does_not():
    clock = Clock()
    sealer, gate = Sealer(KEY, clock), Gate(KEY, clock=clock)
    assert all(gate.open(sealer.seal(packet(5)), 5) is not None for _ in range(100))   # same µs
    clock.t -= 5.0   # the wall clock stepped back
    assert gate.open(sealer.seal(packet(5)), 5) is not None
    only(gate)


# -- the in-process link -----------------------------------------------------------------------

def _delivered(ep):
    """Every packet that reaches ``ep``'s neighbours table (deliver is the only way in)."""
    got = []
    deliver = ep.deliver

    def record(p, at=None):
        got.append(p)
        deliver(p, at)

    ep.deliver = record
    return got


@pytest.mark.parametrize("key", [KEY, None], ids=["keyed", "unkeyed"])
def test_local_link_rogue_never_reaches_a_drone_with_a_key(key):
    """Drones 0, 1, 2 fly; 2 drops out; a rogue radio speaks as 2 (dropped) and 1 (live): unsigned,
    signed with another key, with a genuine packet's bytes changed, and replaying captured packets.
    Without the swarm key the rogue gets through — the attack this stops."""
    link = make_link("local", ChannelModel(range_m=10.0), key=key)
    eps = [link.endpoint(i) for i in range(3)]
    got = [_delivered(ep) for ep in eps]
    captured = []
    tx = link.transmit

    def tap(slot, data):   # a rogue listening on the air
        captured.append((slot, data))
        tx(slot, data)

    link.transmit = tap
    for k in range(5):
        for i, ep in enumerate(eps):
            ep.publish(packet(i, i * 0.5, 0.0, t=k * 0.1))
        for ep in eps:                                        # each decision reads what arrived
            ep.neighbours(1.0)
    link.transmit = tx
    asyncio.run(eps[2].close())                               # drone 2 drops out
    beside = dict(x=0.5, y=0.3, mark=ROGUE)                   # a point beside the centroid
    rogue = [(2, packet(2, **beside).encode()), (1, packet(1, **beside).encode()),
             (2, Sealer(OTHER).seal(packet(2, **beside))), (1, Sealer(OTHER).seal(packet(1, **beside)))]
    genuine = next(d for s, d in captured if s == 1)
    bad = bytearray(genuine)
    bad[44:48] = np.float32(ROGUE).tobytes()                  # its message changed, MAC kept
    rogue.append((1, bytes(bad)))
    for slot, data in rogue + captured:
        link.transmit(slot, data)
        for ep in eps[:2]:                                    # straight to a drone, past the hub
            ep.receive(data, slot)
    reached = [p for g in got for p in g if p.message is not None and (p.message == ROGUE).any()]
    hub, drones = link.gate.rejected, [ep.gate.rejected for ep in eps[:2]]
    if key is None:
        assert reached, "without a key the rogue should get through (else this test proves nothing)"
        return
    assert reached == []
    assert hub["unsigned"] == 2 and hub["bad_mac"] == 3
    assert hub["replayed"] == len(captured)
    for d in drones:
        assert d["unsigned"] == 2 and d["bad_mac"] == 3 and d["replayed"] > 0
    heard = {p.sender for p, _ in eps[0].neighbours(1e9)}
    assert heard == {1, 2}                                    # its genuine neighbours are still there


def test_local_link_with_jitter_rejects_nothing_genuine():
    """Latency jitter reorders a sender's packets at the receiver: all are still taken."""
    now = [0.0]
    link = make_link("local", ChannelModel(range_m=10.0, latency_s=0.1, jitter_s=0.08, seed=3), key=KEY)
    a, b = link.endpoint(0), link.endpoint(1)
    b.clock = lambda: now[0]
    b.publish(packet(1, 1.0, 0.0, t=-0.01))   # b was there before a speaks
    order = []
    deliver = b.deliver
    b.deliver = lambda p, at=None: (order.append(p.time_s), deliver(p, at))
    for k in range(200):
        a.publish(packet(0, 0.0, 0.0, t=k * 0.01))
        now[0] += 0.01
        b.neighbours(1.0)
    now[0] += 1.0
    b.neighbours(1.0)
    assert len(order) == 200 and order != sorted(order)   # every packet, some out of order
    assert link.gate.total == 0 and b.gate.total == 0


# -- the CLI ----------------------------------------------------------------------------------

def test_parse_link_key_from_hex_and_file(tmp_path):
    assert parse_link_key(KEY.hex()) == KEY
    f = tmp_path / "swarm.key"
    f.write_text(KEY.hex()[:32] + "\n" + KEY.hex()[32:] + "\n")
    assert parse_link_key(path=str(f)) == KEY
    assert parse_link_key() is None
    for bad in ("zz" * 32, KEY.hex()[:-2], ""):
        with pytest.raises(ValueError, match="64 hex digits"):
            parse_link_key(bad)
    with pytest.raises(ValueError, match="cannot read"):
        parse_link_key(path=str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="not both"):
        parse_link_key(KEY.hex(), str(f))


@pytest.mark.parametrize("args, words", [
    (["--link-key", "abc"], ["--link-key", "64 hex digits"]),
    (["--link-key-file", "/nonexistent/swarm.key"], ["cannot read"]),
    (["--link-key", KEY.hex(), "--signing-key", KEY.hex()], ["must differ from --signing-key"]),
])
def test_fly_bad_link_key_is_one_line(tmp_path, capsys, args, words):
    from consdecaf.cli import main

    from bridge_helpers import tiny_policy

    rc = main(["fly", "--policy", str(tiny_policy(tmp_path / "p.pt")), "--connect", "udpin:0.0.0.0:1",
               "--out", str(tmp_path / "o"), *args])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "Traceback" not in err
    for w in words:
        assert w in err


def test_link_relay_bad_link_key_is_one_line(capsys):
    from consdecaf.cli import main

    assert main(["link-relay", "--link", "mqtt://127.0.0.1:1", "--link-key", "00"]) == 2
    err = capsys.readouterr().err.strip()
    assert "64 hex digits" in err and "\n" not in err


# -- end to end on a real mosquitto: a rogue client on the swarm's broker ------------------------

async def until(cond, what, timeout=15.0):
    """Wait for ``cond()`` (a deadline for a condition to come true, not a timing assert)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not cond():
        if loop.time() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


class MqttSwarm:
    """Drones 0..n-1 as MQTT endpoints (one broker login each) publishing every 50 ms, and a relay."""

    def __init__(self, url, key, positions, creds=None):
        self.url, self.key, self.positions, self.creds = url, key, positions, creds or {}

    def _opts(self, who):
        user, pw = self.creds.get(who, (None, None))
        return dict(username=user, password=pw)

    async def __aenter__(self):
        from bridge.link.mqtt import BrokerConfig
        from bridge.link.relay import start_relay

        self.relay = await start_relay(BrokerConfig.from_url(self.url, **self._opts("relay")),
                                       ChannelModel(range_m=10.0), key=self.key)
        self.eps, self.got = [], []
        for i in range(len(self.positions)):
            ep = make_link(self.url, ChannelModel(), key=self.key, **self._opts(i)).endpoint(i)
            self.got.append(_delivered(ep))
            await ep.start()
            self.eps.append(ep)
        self.live = set(range(len(self.eps)))
        self.task = asyncio.create_task(self._publish())
        return self

    async def _publish(self):
        loop = asyncio.get_running_loop()
        while True:
            for i in sorted(self.live):
                self.eps[i].publish(packet(i, *self.positions[i], t=loop.time()))
            await asyncio.sleep(0.05)

    def hears(self, i):
        return {p.sender for p, _ in self.eps[i].neighbours(0.5)}

    async def drop(self, i):
        self.live.discard(i)
        await self.eps[i].close()

    def reached(self):
        return [(i, p.sender) for i, g in enumerate(self.got) for p in g
                if p.message is not None and (p.message == ROGUE).any()]

    async def __aexit__(self, *exc):
        from bridge.link.relay import stop_relay

        self.task.cancel()
        await asyncio.gather(self.task, return_exceptions=True)
        for ep in self.eps:
            await ep.close()
        await stop_relay(self.relay)


async def _rogue_client(url_port, captured, subscribe, **login):
    import aiomqtt

    client = aiomqtt.Client("127.0.0.1", url_port, identifier="rogue", **login)
    await client.__aenter__()
    for topic in subscribe:
        await client.subscribe(topic)

    async def listen():
        async for m in client.messages:
            captured.append((m.topic.value, bytes(m.payload)))

    return client, asyncio.create_task(listen())


POSITIONS = [(0.0, 0.0), (1.0, 0.0), (0.5, 0.8)]
BESIDE = dict(x=0.5, y=0.3, mark=ROGUE)   # a point beside the swarm's centroid


@pytest.mark.parametrize("key", [KEY, None], ids=["keyed", "unkeyed"])
def test_mqtt_rogue_impersonating_live_and_dropped_drones_is_rejected_and_counted(tmp_path, key):
    """Drones 0, 1, 2 through a real mosquitto (no ACL: anyone may publish anywhere) and a relay;
    a rogue client listens to everything, then, after drone 2 has dropped out, speaks as 2 and as
    1 (live) — unsigned, signed with another key, a genuine packet with a byte changed — straight
    to drone 0 past the relay, and replays what it captured. With the swarm key none of it reaches
    a drone's neighbours and each is counted; without one the attack works (the control)."""
    from bridge_helpers import Broker

    broker = Broker(tmp_path).start()

    async def main():
        captured = []
        async with MqttSwarm(broker.url, key, POSITIONS) as swarm:
            rogue, listener = await _rogue_client(broker.port, captured, ["test/#"])
            try:
                await until(lambda: all(swarm.hears(i) == {0, 1, 2} - {i} for i in range(3)), "the swarm")
                await asyncio.sleep(0.3)   # capture a few more rounds
                await swarm.drop(2)
                seen = list(captured)
                genuine1 = next(d for t, d in seen if t == "test/tx/1")
                tampered = bytearray(genuine1)
                tampered[44:48] = np.float32(ROGUE).tobytes()
                forged = [("test/tx/2", packet(2, **BESIDE).encode()), ("test/tx/1", packet(1, **BESIDE).encode()),
                          ("test/tx/2", Sealer(OTHER).seal(packet(2, **BESIDE))),
                          ("test/tx/1", Sealer(OTHER).seal(packet(1, **BESIDE))),
                          ("test/tx/1", bytes(tampered)),
                          ("test/rx/0/2", packet(2, **BESIDE).encode())]          # past the relay
                replays = [(t, d) for t, d in seen if t.startswith(("test/tx/1", "test/tx/2", "test/rx/0/"))][-60:]
                for topic, data in forged + replays:
                    await rogue.publish(topic, data)
                tx_replays = sum(t.startswith("test/tx/") for t, _ in replays)
                rx_replays = len(replays) - tx_replays
                relay, drone0 = swarm.relay.gate.rejected, swarm.eps[0].gate.rejected
                if key is None:
                    await until(lambda: swarm.reached(), "the rogue's packet at a drone (no key)")
                    return swarm.reached(), relay, drone0
                await until(lambda: relay["replayed"] + relay["old"] == tx_replays and relay["bad_mac"] == 3
                            and drone0["unsigned"] == 1 and drone0["replayed"] + drone0["old"] == rx_replays,
                            f"every rogue packet counted (relay {relay}, drone 0 {drone0})")
                n0 = swarm.eps[0].received
                await until(lambda: swarm.eps[0].received > n0 + 10, "drone 0 hearing on")
                assert swarm.hears(0) == {1} and swarm.hears(1) == {0}
                return swarm.reached(), dict(relay), dict(drone0)
            finally:
                listener.cancel()
                await rogue.__aexit__(None, None, None)

    try:
        reached, relay, drone0 = asyncio.run(main())
    finally:
        broker.stop()
    if key is None:
        assert reached
        return
    assert reached == []
    assert relay["unsigned"] == 2 and relay["bad_mac"] == 3 and relay["topic"] == 0
    assert drone0["unsigned"] == 1 and drone0["bad_mac"] == 0


def test_mqtt_acl_confines_every_login_to_its_own_topics(tmp_path):
    """The shipped ACL (examples/mosquitto.acl) with a password per drone: a rogue with drone 1's
    stolen login (not the swarm key) cannot read the drones' packets, cannot publish as 2 or to a
    drone directly (the broker drops it), and what it may publish — on tx/1 — is rejected by the
    relay: a captured packet of 2 ("topic") or an unsigned one. Anonymous logins are refused."""
    import aiomqtt

    from bridge_helpers import Broker

    acl = __import__("pathlib").Path(__file__).resolve().parent.parent / "examples" / "mosquitto.acl"
    creds = {i: (str(i), f"pw-{i}") for i in range(3)} | {"relay": ("relay", "pw-relay")}
    broker = Broker(tmp_path, users=dict(creds.values()), acl=acl).start()

    async def main():
        captured = []
        async with MqttSwarm(broker.url, KEY, POSITIONS, creds) as swarm:
            await until(lambda: all(swarm.hears(i) == {0, 1, 2} - {i} for i in range(3)), "the swarm under the ACL")
            with pytest.raises(aiomqtt.MqttError):
                async with aiomqtt.Client("127.0.0.1", broker.port, identifier="anonymous"):
                    pass
            rogue, listener = await _rogue_client(broker.port, captured, ["test/tx/+", "test/rx/#"],
                                                  username="1", password="pw-1")
            try:
                await until(lambda: sum(t == "test/rx/1/2" for t, _ in captured) >= 5, "the rogue hearing 2 as drone 1")
                await swarm.drop(2)
                from2 = [d for t, d in captured if t == "test/rx/1/2"][-5:]
                denied = [("test/tx/2", packet(2, **BESIDE).encode()), ("test/rx/0/2", packet(2, **BESIDE).encode())]
                denied += [("test/tx/2", d) for d in from2]
                allowed = [("test/tx/1", d) for d in from2] + [("test/tx/1", packet(1, **BESIDE).encode())]
                for topic, data in denied + allowed:
                    await rogue.publish(topic, data)
                relay, drone0 = swarm.relay.gate.rejected, swarm.eps[0].gate.rejected
                # the broker passes one client's packets on in order: once the allowed ones are counted,
                # the denied ones before them would have been too
                await until(lambda: relay["topic"] == len(from2) and relay["unsigned"] == 1, "the relay's count")
                n0 = swarm.eps[0].received
                await until(lambda: swarm.eps[0].received > n0 + 10, "drone 0 hearing on")
                return list(captured), dict(relay), dict(drone0), swarm.reached()
            finally:
                listener.cancel()
                await rogue.__aexit__(None, None, None)

    try:
        captured, relay, drone0, reached = asyncio.run(main())
    finally:
        broker.stop()
    assert captured and all(t.startswith("test/rx/1/") for t, _ in captured)   # tx/+ and rx/0, rx/2 unreadable
    assert relay == {r: {"topic": 5, "unsigned": 1}.get(r, 0) for r in REASONS}
    assert drone0 == {r: 0 for r in REASONS}
    assert reached == []


class PahoRogue:
    """The attacker of issue #23 as a plain paho client in its own thread: it listens to every
    drone's packets; once a drone has been silent for ``silent_s`` wall seconds (dropped out) it
    speaks as that drone — unsigned, from a point beside the live drones' centroid — and replays
    that drone's captured packets; it also speaks (unsigned) as one live drone."""

    def __init__(self, port, prefix="test", silent_s=0.5):
        import threading

        import paho.mqtt.client as mqtt

        self.prefix, self.silent_s = prefix, silent_s
        self.last, self.pos, self.captured = {}, {}, {}
        self.sent_as_dropped = self.sent_as_live = 0
        self.lock, self.stop = threading.Lock(), threading.Event()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="rogue")
        self.client.on_message = self._on_message
        self.client.connect("127.0.0.1", port)
        self.client.subscribe(f"{prefix}/tx/+")
        self.client.loop_start()
        self.thread = threading.Thread(target=self._attack, daemon=True)
        self.thread.start()

    def _on_message(self, client, userdata, msg):
        import time

        try:
            sender = int(msg.topic.rsplit("/", 1)[1])
            p = Packet.decode(msg.payload)
        except (ValueError, IndexError):
            return
        if p.message is not None and (p.message == ROGUE).any():
            return   # its own
        with self.lock:
            self.last[sender], self.pos[sender] = time.monotonic(), p.position[:2]
            self.captured.setdefault(sender, []).append(bytes(msg.payload))

    def _attack(self):
        import time

        while not self.stop.wait(0.05):
            now = time.monotonic()
            with self.lock:
                live = [k for k, t in self.last.items() if now - t < 0.5]
                dropped = [k for k, t in self.last.items() if now - t > self.silent_s]
                if not live:
                    continue
                c = np.mean([self.pos[k] for k in live], axis=0)
                for k in dropped:
                    self.client.publish(f"{self.prefix}/tx/{k}", packet(k, c[0] + 0.3, c[1], mark=ROGUE).encode())
                    self.client.publish(f"{self.prefix}/tx/{k}", self.captured[k][self.sent_as_dropped % len(self.captured[k])])
                    self.sent_as_dropped += 2
                self.client.publish(f"{self.prefix}/tx/{live[0]}", packet(live[0], c[0], c[1] + 0.3, mark=ROGUE).encode())
                self.sent_as_live += 1

    def close(self):
        self.stop.set()
        self.thread.join(5)
        self.client.loop_stop()
        self.client.disconnect()


@pytest.mark.slow
def test_fly_with_a_rogue_on_the_broker_keeps_the_ghost_out(tmp_path):
    """A real ``consdecaf fly`` (3 simulated drones, one dropped out, MQTT with --link-key) while a
    rogue client on the open broker speaks as the dropped drone and a live one: the relay rejects
    its packets (counted in summary.json and relay.log) and after the drop-out no drone's decision
    counts more neighbours than there are other drones alive — the ghost never flies with them."""
    import json

    from bridge.flightlog import read_log
    from bridge_helpers import Broker, consdecaf, free_udp_block, tiny_policy

    broker = Broker(tmp_path).start()
    rogue = PahoRogue(broker.port)
    out = tmp_path / "run"
    try:
        r = consdecaf("fly", "--policy", tiny_policy(tmp_path / "tiny.pt"), "--drones", 3, "--speedup", 4,
                      "--link", broker.url, "--link-key", KEY.hex(), "--drop-every", 30, "--drop-floor", 2,
                      "--max-time", 12, "--base-port", free_udp_block(3), "--client-port", free_udp_block(3),
                      "--out", out, "--quiet", "--no-plot", timeout=240)
    finally:
        rogue.close()
        broker.stop()
    assert r.returncode == 0, r.stderr + r.stdout
    assert "signed (HMAC-SHA256, --link-key)" in r.stdout.splitlines()[0]
    summary = json.loads((out / "summary.json").read_text())
    (drop,) = summary["dropouts"]
    assert rogue.sent_as_dropped > 0 and rogue.sent_as_live > 0
    relay = summary["link_rejected"]["relay"]
    assert summary["link_auth"] and relay["unsigned"] > 0 and relay["replayed"] + relay["old"] > 0
    assert "rejected" in (out / "relay.log").read_text()
    gone = max(e["t"] for e in read_log(out / f"drone{drop['drone']}.jsonl") if e["kind"] == "decision")
    for i in {0, 1, 2} - {drop["drone"]}:
        after = [e["neighbours"] for e in read_log(out / f"drone{i}.jsonl")
                 if e["kind"] == "decision" and e["t"] > gone + 1.0]
        assert after and max(after) <= 1, (i, after)


def test_link_relay_process_logs_what_it_rejects(tmp_path):
    """``consdecaf link-relay --link-key-file`` as its own process: its start line says the link is
    signed, a forged packet gets one line at once, and Ctrl-C prints the counts."""
    import select
    import signal
    import subprocess
    import sys

    import paho.mqtt.client as mqtt

    from bridge_helpers import Broker

    broker = Broker(tmp_path).start()
    keyfile = tmp_path / "swarm.key"
    keyfile.write_text(KEY.hex() + "\n")
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from consdecaf.cli import main; sys.exit(main())",
                             "link-relay", "--link", broker.url, "--link-key-file", str(keyfile)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=__import__("pathlib").Path(__file__).resolve().parent.parent)
    try:
        first = proc.stdout.readline()
        assert "link-relay:" in first and "signed (HMAC-SHA256, --link-key)" in first, first
        rogue = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="rogue")
        rogue.connect("127.0.0.1", broker.port)
        rogue.loop_start()
        line = ""
        for _ in range(100):   # the relay subscribes just after its start line: publish until it hears
            rogue.publish("test/tx/7", packet(7, **BESIDE).encode()).wait_for_publish(5)
            rogue.publish("test/tx/3", Sealer(KEY).seal(packet(7)))   # a key holder on 3's topic
            if select.select([proc.stdout], [], [], 0.1)[0]:
                line = proc.stdout.readline()
                break
        for _ in range(5):   # it hears us now: both kinds again, so both are counted before Ctrl-C
            rogue.publish("test/tx/7", packet(7, **BESIDE).encode()).wait_for_publish(5)
            rogue.publish("test/tx/3", Sealer(KEY).seal(packet(7))).wait_for_publish(5)
        __import__("time").sleep(0.5)
        rogue.loop_stop()
        rogue.disconnect()
        assert "rejected a packet on test/tx/7: no signature" in line or "test/tx/3 claiming sender 7" in line, line
        proc.send_signal(signal.SIGINT)
        rest = proc.communicate(timeout=20)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
        broker.stop()
    assert "Traceback" not in rest
    counts = [ln for ln in rest.splitlines() if ln.startswith("link-relay: rejected ") and "packets (" in ln]
    assert counts and "unsigned" in counts[-1] and "topic" in counts[-1], rest
