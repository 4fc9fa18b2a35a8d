"""Batched decisions (``bridge.batch``, ``consdecaf.policy.step_many``): each row of the batch is
the decision its drone would have made alone; a flight forms batches and flies."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
import torch

from consdecaf.observation import local_observation, local_observations
from consdecaf.policy import load_policy, step_many

from bridge_helpers import free_udp_block, tiny_policy

DEST = (0.0, 10.0)


def _drones(rng, n: int, most: int = 12, size: int = 0):
    """``n`` drones' own state and what their links delivered: some hear nobody, some more
    senders than the policy has slots, at any range."""
    out = []
    for b in range(n):
        k = 0 if b == 0 else most if b == 1 else int(rng.integers(0, most))
        msgs = rng.normal(size=(k, size)).astype(np.float32) if size and k else None
        out.append((rng.uniform(-2, 2, 2), rng.uniform(-1, 1, 2), rng.uniform(-3.5, 3.5, (k, 2)),
                    rng.uniform(-1, 1, (k, 2)), msgs))
    return out


def test_local_observations_rows_are_each_drones_own():
    rng = np.random.default_rng(0)
    drones = _drones(rng, 9, size=5)
    own_msgs = [rng.normal(size=5).astype(np.float32) for _ in drones]
    batch = local_observations([d[0] for d in drones], [d[1] for d in drones], [d[2] for d in drones],
                               [d[3] for d in drones], DEST, 2.5, 8, own_messages=own_msgs,
                               neighbour_messages=[d[4] for d in drones])
    assert batch.flat().shape[:2] == (9, 1)
    for b, (p, v, nbr_p, nbr_v, msgs) in enumerate(drones):
        one = local_observation(p, v, nbr_p, nbr_v, DEST, 2.5, 8, own_message=own_msgs[b], neighbour_messages=msgs)
        assert torch.allclose(batch.flat()[b], one.flat()[0], atol=1e-6)
        assert torch.equal(batch.visible[b], one.visible[0])
        assert torch.allclose(batch.messages[b], one.messages[0], atol=1e-6)
        assert torch.allclose(batch.own_message[b], one.own_message[0])
    assert not batch.visible[0].any() and batch.visible[1].sum() > 0   # nobody heard; more than slots


@pytest.mark.parametrize("spec", ["bundled", "classical", "tiny"])
def test_step_many_makes_each_drones_own_decision(spec, tmp_path):
    """Twins deciding in one forward, over several periods (messages kept per drone), against
    separately loaded policies deciding one by one; agent slots given to some drones only."""
    path = tiny_policy(tmp_path / "tiny.pt") if spec == "tiny" else spec
    n = 10
    base = load_policy(path, fleet=n)
    twins = [base.twin() for _ in range(n)]
    alone = [load_policy(path, fleet=n) for _ in range(n)]
    rng = np.random.default_rng(1)
    slots = [b if b < 4 else None for b in range(n)]
    for _ in range(3):
        drones = _drones(rng, n, size=base.message_size)
        out = step_many(twins, *[[d[k] for d in drones] for k in range(5)], DEST, slots)
        for b, d in enumerate(drones):
            accel, message = alone[b].step(*d, DEST, agent_index=slots[b])
            assert np.allclose(out[b][0], accel, atol=1e-5), (spec, b)
            if message is not None:
                assert torch.allclose(out[b][1], message, atol=1e-5)
                assert torch.allclose(twins[b].message, alone[b].message, atol=1e-5)
    assert twins[0].model is twins[1].model and twins[0].message is not twins[1].message


def test_step_many_refuses_policies_that_are_not_twins():
    a, b = load_policy("bundled"), load_policy("bundled")
    d = _drones(np.random.default_rng(2), 2, size=a.message_size)
    with pytest.raises(ValueError, match="twins"):
        step_many([a, b], *[[x[k] for x in d] for k in range(5)], DEST)


@pytest.mark.slow
@pytest.mark.parametrize("batch", [True, False])
def test_flight_forms_batches(batch, tmp_path):
    """Six drones in one process, free-running at 1x: batched, decisions share forwards, and the
    per-drone schedule still flies. (Not lockstep: there every drone decides alone, so that a
    stepped flight stays a function of its seed.)"""
    from bridge.fleet import MissionConfig
    from bridge.frames import GeodeticOrigin
    from bridge.mission import fly
    from bridge.sim_process import SimProcess

    n = 6
    sim = SimProcess(n, 1.0, base_port=free_udp_block(n), client_port=free_udp_block(n))
    sim.start()
    try:
        urls = [f"udpin:0.0.0.0:{e['client_port']}" for e in sim.ready["endpoints"]]
        base = load_policy(tiny_policy(tmp_path / "tiny.pt"))
        mission = MissionConfig(drop_every=0, max_time_s=3.0, connect_timeout=20, takeoff_timeout=60)
        summary, fleet = asyncio.run(fly(base.twin, urls, speedup=1.0, mission=mission, batch=batch,
                                         origin=GeodeticOrigin(*sim.ready["origin"])))
    finally:
        sim.stop()
    assert summary["outcome"] in ("completed", "failsafe")   # (a loaded machine: deadline failsafes)
    assert all(a.errors == 0 for a in fleet.agents)
    assert summary["decisions"] >= n
    batches = summary["decision_batches"]
    if batch:
        assert batches["decisions"] == summary["decisions"]
        assert batches["largest"] > 1 and batches["forwards"] < batches["decisions"]
        lock = asyncio.run(_lockstep_batches(tmp_path))
        assert lock is None   # lockstep: every drone decides alone
    else:
        assert batches is None


async def _lockstep_batches(tmp_path):
    """``decision_batches`` of a short lockstep flight of two drones asked to batch."""
    from bridge.fleet import MissionConfig
    from bridge.frames import GeodeticOrigin
    from bridge.mission import fly
    from bridge.sim_process import SimProcess

    sim = SimProcess(2, 4.0, base_port=free_udp_block(2), client_port=free_udp_block(2), extra=["--lockstep"])
    sim.start()
    try:
        urls = [f"udpin:0.0.0.0:{e['client_port']}" for e in sim.ready["endpoints"]]
        base = load_policy(tiny_policy(tmp_path / "tiny2.pt"))
        mission = MissionConfig(drop_every=0, max_time_s=1.0, connect_timeout=20, takeoff_timeout=60)
        summary, _ = await fly(base.twin, urls, speedup=4.0, mission=mission, lockstep=True,
                               origin=GeodeticOrigin(*sim.ready["origin"]))
    finally:
        sim.stop()
    assert summary["decisions"] > 0
    return summary["decision_batches"]
