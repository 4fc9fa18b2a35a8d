"""The classical controller (``consdecaf.controllers``): a policy like any other, no learning."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from consdecaf.controllers import classical_policy
from consdecaf.formations import formation
from consdecaf.metrics import hausdorff
from consdecaf.policy import PolicyError, load_policy
from training.env import EnvConfig
from training.evaluate import evaluate


def _map_ids(message: torch.Tensor, n_max: int) -> set[int]:
    """Ids on a classical message's map (rows with freshness > 0)."""
    return {int(i) for i in torch.nonzero(message.view(n_max, 3)[:, 2] > 0).flatten()}


@pytest.mark.parametrize("n", [5, 12])
def test_classical_forms_in_the_evaluation_protocol(n):
    policy = load_policy("classical")
    assert policy.algo == "classical" and policy.n_max >= 12 and policy.message_size == 3 * policy.n_max
    env = EnvConfig(**{**policy.env_config, "episode_length": 140})  # forms in 7-9 s: room to spare
    result = evaluate(policy.model, env, policy.action_scale, episodes=4, agents=n)
    assert result["success_rate"] == 1.0 and result["final_hd"] < 0.15, result


def test_without_the_map_the_classical_controller_counts_only_what_it_sees_and_fails():
    """The map is what lets it count the swarm: ablated to the local count at delta_obs 2 m, drones
    match to the formation of too few drones (so this ablation row can fail, and does)."""
    from consdecaf.ablation import ablated, switches_of

    policy = load_policy("classical:delta_obs=2")
    assert switches_of(policy.model) == ["relay"]
    env = EnvConfig(**{**policy.env_config, "episode_length": 140})
    with ablated(policy.model, ["relay"]):
        off = evaluate(policy.model, env, 1.0, episodes=6, agents=8)
    on = evaluate(policy.model, env, 1.0, episodes=6, agents=8)
    assert on["success_rate"] == 1.0 and off["success_rate"] < 0.5, (on, off)


def test_drones_that_see_different_parts_of_the_swarm_still_pick_distinct_points():
    """16 drones at rest scattered over 5 m around the destination, delta_obs 3 m: each sees only
    part of the swarm. Once the maps have flooded, every drone matches the whole map, so the 16
    points are distinct; matching only what each one sees (the match hint of the learned
    policies, the classical controller before) gives two drones one point (the cause of 4 of 50
    episodes at n = 16 ending unformed, docs/classical.md)."""
    from consdecaf.controllers import ClassicalController
    from consdecaf.observation import build_observation

    model = ClassicalController(16)
    dest = torch.tensor([0.0, 10.0])
    pos = dest + (torch.rand(1, 16, 2, generator=torch.Generator().manual_seed(3)) * 2 - 1) * 2.5
    vel, active = torch.zeros_like(pos), torch.ones(1, 16, dtype=torch.bool)
    message = None
    for _ in range(16):  # the map floods one hop per step
        obs = build_observation(pos, vel, active, dest, 3.0, 16, messages=message)
        _, message, _, _ = model(obs)
    obs = build_observation(pos, vel, active, dest, 3.0, 16, messages=message)
    assert obs.visible.sum(-1).max() < 15  # nobody sees everyone, every map counts 16
    assert torch.all(model._relayed(obs)[1] == 16)
    model._relay_cache = None
    on_map = model.own_point(obs)
    model._relay_cache = None
    seen_only = model.hint.solve(obs, model._swarm_size(obs))      # matched_point: what it sees only
    model._relay_cache = None
    assert len(torch.unique(on_map[0], dim=0)) == 16
    assert len(torch.unique(seen_only[0], dim=0)) < 16
    ring = formation(16)  # and the points are the formation's (relative to the destination)
    assert torch.cdist(on_map[0], ring).min(-1).values.max() < 1e-5


def test_a_drone_that_hears_nobody_keeps_its_map():
    """Four drones that have flooded their maps; then drone 3 is alone, out of range, for longer
    than the map's memory (n_max periods). It still counts four and steers to its point of the
    4-drone formation, not to the destination (the formation of one drone); the others, who
    still hear each other, age drone 3's row out as before and count three."""
    from consdecaf.controllers import ClassicalController
    from consdecaf.observation import build_observation

    model = ClassicalController(8)
    dest = torch.tensor([0.0, 10.0])
    pos = torch.tensor([[[0.0, 10.0], [1.0, 10.0], [0.0, 11.0], [1.0, 11.0]]])
    vel, active = torch.zeros_like(pos), torch.ones(1, 4, dtype=torch.bool)
    message = None
    for _ in range(3):
        obs = build_observation(pos, vel, active, dest, 3.0, 8, messages=message)
        _, message, _, _ = model(obs)
    pos[0, 3] = torch.tensor([20.0, 20.0])  # out of everyone's range
    for _ in range(12):
        obs = build_observation(pos, vel, active, dest, 3.0, 8, messages=message)
        _, message, _, _ = model(obs)
    assert not obs.visible[0, 3].any()
    sizes = model._relayed(obs)[1][0].tolist()
    model._relay_cache = None
    assert sizes == [3, 3, 3, 4]
    point = model.own_point(obs)[0, 3]
    model._relay_cache = None
    assert torch.cdist(point[None], formation(4)).min() < 1e-5 and point.norm() > 0.5


def test_classical_flies_any_swarm_size_and_shape():
    policy = load_policy("classical", shape="grid", fleet=24)
    assert policy.n_max == 24 and policy.fleet_range == (2, 24) and policy.env_config["shape"] == "grid"
    assert load_policy("classical:n_max=12", fleet=24).n_max == 12  # an explicit n_max wins
    assert load_policy("classical").fleet_range == (2, 16)
    policy = load_policy("classical", shape="grid")
    env = EnvConfig(**{**policy.env_config, "episode_length": 110}).for_swarm(10)
    result = evaluate(policy.model, env, policy.action_scale, episodes=1, agents=10)
    assert result["success_rate"] == 1.0 and result["final_hd"] < 0.15, result  # the 10-grid, by the env's metric
    with pytest.raises(PolicyError, match="unknown formation shape"):
        load_policy("classical", shape="star")


def test_a_drone_beyond_delta_obs_is_counted_through_the_relay():
    """Three drones in a line 1.5 m apart, delta_obs 2 m: drone 0 never sees drone 2, yet after two
    hops of messages (what the bridge's link carries) drone 2 is on its map and it steers to
    its point of the 3-drone formation, not the 2-drone one."""
    policies = [classical_policy("classical:delta_obs=2,n_max=8") for _ in range(3)]
    for p in policies:
        p.reset()
    pos = np.array([[0.0, 10.0], [1.5, 10.0], [3.0, 10.0]])
    vel = np.zeros_like(pos)
    dest = (1.5, 10.0)
    messages = [None] * 3
    known = []
    for _ in range(3):
        out = []
        for i, p in enumerate(policies):
            seen = [j for j in range(3) if j != i and np.hypot(*(pos[j] - pos[i])) < 2.0]
            nbr_msgs = torch.stack([messages[j] for j in seen]) if messages[0] is not None else None
            out.append(p.step(pos[i], vel[i], pos[seen], vel[seen], nbr_msgs, dest, agent_index=i))
        messages = [m for _, m in out]
        known.append(_map_ids(messages[0], 8))
    assert known == [{0}, {0, 1}, {0, 1, 2}]  # its own row, then one hop per exchange
    # drone 0 now solves the matching for 3 drones: the 3-ring's westmost point is its partner
    ring = formation(3) + torch.tensor(dest)
    west = ring[torch.argmin(ring[:, 0])].numpy()
    accel, _ = policies[0].step(pos[0], vel[0], pos[[1]], vel[[1]], messages[1][None], dest, agent_index=0)
    expected = np.clip(-1.5 * (pos[0] - west), -2.0, 2.0)
    np.testing.assert_allclose(accel, expected, atol=1e-5)


class _FakeVehicle:
    """Just what ``bridge.agent.Agent`` touches in formation flight, as a double integrator."""

    def __init__(self, xy):
        from bridge.flavours import PX4
        from bridge.vehicle import Telemetry

        self.flavour = PX4
        self.telemetry = Telemetry(time_s=0.0, position=np.array([*xy, 2.0]), velocity=np.zeros(3),
                                   rel_alt=2.0, last_wall=time.perf_counter(),
                                   custom_mode=PX4.custom_mode(PX4.offboard))
        self.position_listeners = []
        self.command = np.zeros(3)

    def send_acceleration(self, accel, altitude=None):
        self.command = np.asarray(accel, float)

    def send_brake(self, altitude=None):  # a failsafe or a late decision: the test fails on it
        raise AssertionError("the controller braked")

    def advance(self, dt):
        tel = self.telemetry
        tel.velocity = tel.velocity + np.r_[self.command[:2], 0.0] * dt
        tel.position = tel.position + tel.velocity * dt
        tel.time_s += dt
        tel.rx_wall = tel.last_wall = time.perf_counter()
        for listener in self.position_listeners:
            listener(tel)


def test_classical_flies_through_the_bridge_controllers_and_local_link():
    """The bridge's own per-drone controllers (``bridge.agent.Agent``) over the in-process link,
    each with its own classical policy, its messages only what the link delivers within range."""
    from bridge.agent import Agent, AgentConfig
    from bridge.link import ChannelModel, make_link

    n, dt = 6, 0.1
    policy = classical_policy("classical:delta_obs=2.5")
    link = make_link("local", ChannelModel(range_m=policy.delta_obs))
    cfg = AgentConfig(dt=dt, accel_limit=2.0, destination=(0.0, 4.0))
    rng = np.random.default_rng(1)
    starts = [(0.0, 0.0)]
    while len(starts) < n:
        p = rng.uniform(-2, 2, 2)
        if all(np.hypot(*(p - np.array(q))) > 0.6 for q in starts):
            starts.append(tuple(p))
    vehicles = [_FakeVehicle(xy) for xy in starts]
    agents = [Agent(i, v, link.endpoint(i), classical_policy("classical:delta_obs=2.5"), cfg)
              for i, v in enumerate(vehicles)]
    for a in agents:
        a.streaming = True
        a.engage()
    for _ in range(250):
        for v in vehicles:
            v.advance(dt)
    final = torch.tensor(np.array([v.telemetry.position[:2] for v in vehicles]), dtype=torch.float32)
    shape = formation(n) + torch.tensor(cfg.destination)
    assert sum(a.decisions for a in agents) >= n * 240 and all(a.errors == 0 for a in agents)
    assert float(hausdorff(final, shape)) < 0.15


@pytest.mark.parametrize("spec, words", [("classical:foo=1", "bad classical option"),
                                          ("classical:kp=fast", "needs a float"),
                                          ("classical:kd=-1", "positive gain"),
                                          ("classical:env=/nonexistent.pt", "no such policy file")])
def test_bad_classical_options_are_one_clear_line(spec, words, capsys):
    from consdecaf.cli import main

    with pytest.raises(PolicyError, match=words):
        load_policy(spec)
    assert main(["eval", spec, "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err


def test_options_and_the_scenario_of_another_policy():
    policy = load_policy("classical:kp=2,kd=2.5,delta_obs=2,n_max=8")
    assert (policy.model.kp, policy.model.kd, policy.delta_obs, policy.n_max) == (2.0, 2.5, 2.0, 8)
    ce1 = load_policy("consdecaf/policies/consmac_n7_ce1.pt")
    same = load_policy("classical:env=consdecaf/policies/consmac_n7_ce1.pt")
    assert same.env_config == ce1.env_config and same.n_max == ce1.n_max


@pytest.mark.slow
def test_fly_classical_over_mavlink_forms_and_runs_the_mission(tmp_path):
    """``consdecaf fly --policy classical``: the real simulator and bridge, 5 drones, one drop-out.
    Formation quality in flight depends on the machine keeping up (docs/results/classical/), so
    this checks that it formed at all and that the mission ran through."""
    import json

    from bridge_helpers import consdecaf, free_udp_block

    base, client = free_udp_block(5), free_udp_block(5)
    out = tmp_path / "run"
    r = consdecaf("fly", "--policy", "classical", "--drones", 5, "--speedup", 2, "--out", out, "--base-port", base,
                  "--client-port", client, "--quiet", "--no-plot", "--drop-every", 150, "--drop-floor", 4,
                  "--max-time", 20, timeout=300)
    assert r.returncode == 0, r.stderr + r.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["policy"] == "classical" and summary["drones_end"] == 4
    assert summary["formed"] and summary["decisions"] > 5 * 100


def test_experiments_take_the_classical_controller(tmp_path, capsys):
    """Table II's scenario (``table2 --policy classical``, no training) and the drop-out experiment."""
    from consdecaf.cli import main

    assert main(["experiment", "table2", "--metrics", "none", "--policy", "classical", "--sizes", "5",
                 "--episodes", "3", "--out", str(tmp_path / "t2")]) == 0
    row = (tmp_path / "t2" / "table2.csv").read_text().splitlines()
    values = dict(zip(row[0].split(","), row[1].split(",")))
    assert float(values["classical_formed_rate"]) == 1.0 and float(values["classical_distance"]) > 0
    assert "| classical |" in (tmp_path / "t2" / "table2.md").read_text()
    assert main(["experiment", "adaptive", "--policy", "classical=classical", "--episodes", "3",
                 "--out", str(tmp_path / "ad")]) == 0
    assert "classical" in (tmp_path / "ad" / "adaptive_summary.md").read_text()
    assert main(["experiment", "table2", "--metrics", "none", "--policy", "hd=classical", "--out", str(tmp_path)]) == 2
    assert "label 'hd' is taken" in capsys.readouterr().err
