"""The limited-range link: packet codec, channel model, local hub and the MQTT path (real mosquitto)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from bridge.link import ChannelModel, LinkError, Packet, PacketError, make_link
from bridge.link.mqtt import BrokerConfig
from bridge.link.relay import Relay

from bridge_helpers import Broker


def packet(sender, x, y, t=0.0, msg_size=4):
    return Packet(sender, 0, t, np.array([x, y, 2.0]), np.array([0.1, 0.2, 0.0]),
                  np.arange(msg_size, dtype=np.float32) + sender)


def test_packet_round_trip_and_garbage():
    p = packet(3, 1.5, -2.0, t=12.25)
    q = Packet.decode(p.encode())
    assert q.sender == 3 and q.time_s == 12.25
    np.testing.assert_allclose(q.position, p.position, atol=1e-6)
    np.testing.assert_array_equal(q.message, p.message)
    assert Packet.decode(Packet(1, 0, 0.0, np.zeros(3), np.zeros(3), None).encode()).message is None
    for bad in (b"", b"hello world, not a packet at all!!!!!!!!!!!!!!", p.encode()[:-3]):
        with pytest.raises(PacketError):
            Packet.decode(bad)


def test_channel_loss_and_latency_statistics():
    ch = ChannelModel(range_m=3.0, loss=0.3, latency_s=0.2, jitter_s=0.05, time_scale=4.0, seed=1)
    draws = [ch.delay() for _ in range(20000)]
    kept = np.array([d for d in draws if d is not None])
    assert abs(1 - len(kept) / len(draws) - 0.3) < 0.02
    assert abs(kept.mean() - 0.2 / 4) < 0.002        # vehicle seconds → wall at speedup 4
    assert abs(kept.std() - 0.05 / 4) < 0.002
    assert (kept >= 0).all()
    assert ch.in_range((0, 0), (2.99, 0)) and not ch.in_range((0, 0), (3.0, 0))
    with pytest.raises(ValueError):
        ChannelModel(loss=1.5)


async def _exchange(link, positions, rounds=3, wait=0.05):
    eps = [link.endpoint(i) for i in range(len(positions))]
    for ep in eps:
        await ep.start()
    for k in range(rounds):   # one instant per round: the hub ranges by where a receiver was before
        for i, ep in enumerate(eps):
            ep.publish(packet(i, *positions[i], t=float(k)))
        await asyncio.sleep(wait)
    heard = [{p.sender for p, _ in ep.neighbours(1e9)} for ep in eps]
    for ep in eps:
        await ep.close()
    return heard, eps


def test_local_link_range_filter():
    # 0 and 1 are 2.5 m apart (in range), 2 is 3.5 m from 1 and 6 m from 0 (out of range).
    link = make_link("local", ChannelModel(range_m=3.0))
    heard, _ = asyncio.run(_exchange(link, [(0, 0), (2.5, 0), (6.0, 0)]))
    assert heard == [{1}, {0}, set()]


def test_local_link_latency_and_loss():
    async def main():
        link = make_link("local", ChannelModel(range_m=10, latency_s=0.2, time_scale=1.0))
        a, b = link.endpoint(0), link.endpoint(1)
        b.publish(packet(1, 1, 0, t=-0.1))  # b announces its position
        a.publish(packet(0, 0, 0))
        assert b.neighbours(1e9) == []      # not yet: 0.2 s latency
        await asyncio.sleep(0.3)
        assert [p.sender for p, _ in b.neighbours(1e9)] == [0]
        lossy = make_link("local", ChannelModel(range_m=10, loss=1.0))
        c, d = lossy.endpoint(0), lossy.endpoint(1)
        d.publish(packet(1, 1, 0, t=-0.1))
        c.publish(packet(0, 0, 0))
        await asyncio.sleep(0.01)
        assert d.neighbours(1e9) == []
    asyncio.run(main())



def test_packet_age_counts_time_held_in_the_link_without_a_shared_clock():
    from bridge.link import Endpoint

    now = [0.0]
    ep = Endpoint(0)
    ep.clock = lambda: now[0]
    offset = 500.0   # the sender's clock runs 500 s ahead: only differences of delays may matter

    def arrive(stamp, at):
        now[0] = at
        ep.deliver(packet(1, 0, 0, t=stamp + offset))

    arrive(0.0, 0.005)                          # the fastest delivery: 5 ms
    now[0] = 0.105
    (_, age), = ep.neighbours(1.0)
    assert age == pytest.approx(0.100)          # arrived 100 ms ago, on time
    arrive(1.0, 1.255)                          # held 250 ms in a queue
    now[0] = 1.305
    (_, age), = ep.neighbours(1.0)
    assert age == pytest.approx(0.050 + 0.250, abs=2e-3)  # + time held beyond the fastest (floor drift < 2 ms)
    arrive(2.0, 2.004)                          # faster than ever: the floor drops to 4 ms
    (_, age), = ep.neighbours(1.0)
    assert age == pytest.approx(0.0, abs=1e-9)
    now[0] = 3.5
    assert ep.neighbours(1.0) == []             # silent for 1.5 s: gone

def test_broker_url_parsing():
    c = BrokerConfig.from_url("mqtts://alice:s%40cret@broker.example:8884/swarm1")
    assert (c.host, c.port, c.prefix, c.username, c.password, c.tls) == \
        ("broker.example", 8884, "swarm1", "alice", "s@cret", True)
    assert BrokerConfig.from_url("mqtt://localhost").port == 1883
    with pytest.raises(LinkError):
        make_link("carrier-pigeon://x", ChannelModel())


def test_mqtt_link_range_filter_through_relay(tmp_path):
    broker = Broker(tmp_path).start()

    async def main():
        link = make_link(broker.url, ChannelModel())
        relay = Relay(link.config, ChannelModel(range_m=3.0))
        task = asyncio.create_task(relay.run())
        await asyncio.wait_for(relay.ready.wait(), 10)
        try:
            return await _exchange(link, [(0, 0), (2.5, 0), (6.0, 0)], rounds=4, wait=0.15)
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    try:
        heard, eps = asyncio.run(main())
    finally:
        broker.stop()
    assert heard == [{1}, {0}, set()]
    assert eps[2].received == 0   # beyond delta_obs: never received, not even once


def test_mqtt_wrong_password_is_one_clear_line(tmp_path):
    broker = Broker(tmp_path, user="drone", password="right").start()

    async def main():
        link = make_link(broker.url, ChannelModel(), username="drone", password="wrong")
        await link.endpoint(0).start()

    try:
        with pytest.raises(LinkError) as err:
            asyncio.run(main())
    finally:
        broker.stop()
    text = str(err.value)
    assert "refused" in text and "password" in text and "\n" not in text


def test_mqtt_no_broker_is_one_clear_line():
    from bridge_helpers import free_port

    async def main():
        await make_link(f"mqtt://127.0.0.1:{free_port()}", ChannelModel()).endpoint(0).start()

    with pytest.raises(LinkError, match="refused the connection"):
        asyncio.run(main())


def test_the_pinned_aiomqtt_takes_the_fast_paths(tmp_path):
    """The link's workarounds under aiomqtt (``bridge/link/mqtt.py``, pinned in pyproject.toml)
    reach the paho client of the installed aiomqtt: a burst published without awaiting arrives
    whole, and through the draining reader. A newer aiomqtt that hid its paho client would fall
    back to the slow public calls and fail here, before a flight falls behind."""
    from bridge.link.mqtt import _paho, publish_now, read_all_pending

    broker = Broker(tmp_path).start()
    config = BrokerConfig.from_url(broker.url)

    async def main():
        got = []
        async with config.client("drain", got.append) as rx, config.client("burst") as tx:
            read_all_pending(rx)
            paho = _paho(rx)
            assert paho is not None and _paho(tx) is not None
            assert paho.loop_read.__qualname__.startswith("read_all_pending")
            await rx.subscribe("test/burst", qos=0)
            await asyncio.sleep(0.2)
            assert all(publish_now(tx, "test/burst", bytes([i])) for i in range(200))
            for _ in range(100):
                if len(got) == 200:
                    break
                await asyncio.sleep(0.05)
        return [bytes(m.payload)[0] for m in got]

    try:
        assert asyncio.run(main()) == list(range(200))
    finally:
        broker.stop()


def test_the_disconnect_race_filter_drops_only_that_error():
    """``quiet_socket_race``: a scheduled ``add_writer`` on a socket closed under it (aiomqtt's
    race at a disconnect) is dropped; any other callback error still reaches the handler before."""
    from bridge.link.mqtt import quiet_socket_race

    seen = []

    async def main():
        loop = asyncio.get_running_loop()
        loop.set_exception_handler(lambda lp, context: seen.append(context["message"]))
        quiet_socket_race(loop)
        quiet_socket_race(loop)            # once per loop: the handler is not stacked
        loop.call_soon(loop.add_writer, -1, print)    # the race: an fd already closed
        loop.call_soon(int, "not a number")            # an error of someone else's
        await asyncio.sleep(0.05)

    asyncio.run(main())
    assert len(seen) == 1 and "int" in seen[0], seen


def test_bench_link_measures_both_links(tmp_path, capsys):
    import json

    from consdecaf.cli import main

    broker = Broker(tmp_path).start()
    try:
        assert main(["bench", "link", "--mqtt", broker.url, "--drones", "3", "--seconds", "1", "--json"]) == 0
    finally:
        broker.stop()
    out = json.loads(capsys.readouterr().out)
    rows = {r["link"]: r for r in out["results"]}
    assert set(rows) == {"local", "mqtt"}
    for r in rows.values():
        assert r["packets"] >= 3 * 2 * 8   # each of 3 endpoints hears 2 others for >= 8 ticks
        assert 0.0 <= r["p50_ms"] <= r["p95_ms"] <= r["p99_ms"] and 0.0 <= r["late_fraction"] <= 1.0
    assert main(["bench", "link", "--drones", "1"]) == 2


def test_local_link_does_not_depend_on_who_publishes_first_at_one_instant():
    """Two drones decide at the same vehicle instant, in either order: each hears the other by where
    it was before that instant, with the same draws of loss and jitter, and neighbours come by id."""
    def run(order):
        now = [0.0]
        link = make_link("local", ChannelModel(range_m=3.0, loss=0.3, latency_s=0.05, jitter_s=0.02, seed=4))
        eps = [link.endpoint(i) for i in range(3)]
        for ep in eps:
            ep.clock = lambda: now[0]
        x = {0: 0.0, 1: 2.9, 2: 1.0}
        heard = []
        for k in range(40):
            now[0] = 0.1 * k
            for i in order:
                x[i] += 0.01 * (i - 1)   # 0 and 1 drift apart across the range, 2 stays between
                eps[i].publish(packet(i, x[i], 0.0, t=now[0]))
            heard.append([[(p.sender, round(age, 9)) for p, age in ep.neighbours(0.25)] for ep in eps])
        return heard

    first = run([0, 1, 2])
    assert first == run([2, 1, 0]) == run([1, 0, 2])
    assert any(len(h[0]) == 2 for h in first) and any(len(h[0]) == 1 for h in first)   # 1 left 0's range
    assert all([s for s, _ in n] == sorted(s for s, _ in n) for h in first for n in h)


def _position_before(ep, t):
    """The rule ``LocalLink.transmit`` applies to every receiver at once, one receiver at a time."""
    for when, xy in reversed(ep._published):
        if when < t:
            return xy
    return ep._published[0][1] if ep._forgot else None


def test_local_hub_reaches_exactly_the_drones_each_one_s_position_before_the_instant_puts_in_range():
    """The hub finds the receivers of a transmission with array operations: the same set as each
    receiver's position last before the packet's instant and ``ChannelModel.in_range``, for
    random tracks published out of step (free-running), endpoints that published nothing yet or
    more instants than are kept, and one that left."""
    rng = np.random.default_rng(3)
    link = make_link("local", ChannelModel(range_m=3.0))
    eps = [link.endpoint(i) for i in range(12)]
    reached = []
    for ep in eps:
        ep.hold = (lambda i: lambda data, via, delay, not_before=0.0, decoded=None: reached.append((i, via)))(ep.id)
    clock = rng.uniform(0.0, 0.3, len(eps))
    asyncio.run(eps[5].close())
    checked = 0
    for _ in range(400):
        i = int(rng.integers(len(eps) - 1))          # drone 11 never publishes
        if i == 5:
            continue
        clock[i] += rng.uniform(0.0, 0.15)
        t = round(float(clock[i]), 2)                # repeated instants replace the last kept one
        x, y = rng.uniform(-4.0, 4.0, 2)
        reached.clear()
        others = [ep for ep in eps if ep.id not in (i, 5)]
        expected = {ep.id for ep in others
                    if (w := _position_before(ep, t)) is not None and link.channel.in_range((x, y), w)}
        eps[i].publish(packet(i, x, y, t=t))
        assert {r for r, _ in reached} == expected and all(via == i for _, via in reached)
        checked += len(expected)
    assert checked > 300 and any(ep._forgot for ep in eps)
