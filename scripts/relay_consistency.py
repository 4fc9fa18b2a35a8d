"""How often the relayed rank consensus and the flooded swarm map are swarm-consistent.

    python scripts/relay_consistency.py                       # jittered formed shapes, delta_obs 2 m
    python scripts/relay_consistency.py --policy runs/n7_relay_mappo_relay/policy.pt --agents 7

Without ``--policy``: for n = 5..8, formed shapes jittered uniformly by ±0.1 / 0.3 / 0.5 m, 500
states each, both relays run for 10 steps on the frozen swarm; prints the share of states where
every drone's rank and size equal the swarm-wide ones (docs/training.md quotes these).
With ``--policy``: flies the policy for one episode in 200 environments and reports, at the final
step, how often its own relay is consistent and how often the consistent and the inconsistent
swarms are formed.
"""

from __future__ import annotations

import argparse

import torch

from consdecaf.formations import formation
from consdecaf.models.relay import RANK_KEY_Y, local_rank, map_channels, relay_consensus, relay_map
from consdecaf.observation import build_observation

DEST = torch.tensor([0.0, 10.0])


def global_rank(pos: torch.Tensor, active: torch.Tensor | None = None) -> torch.Tensor:
    key = pos[..., 0] + RANK_KEY_Y * pos[..., 1]
    if active is not None:
        key = key.masked_fill(~active, float("inf"))
    return torch.argsort(torch.argsort(key, dim=-1), dim=-1)


def jittered(delta_obs: float) -> None:
    gen = torch.Generator().manual_seed(0)
    for jitter in (0.1, 0.3, 0.5):
        for n in (5, 6, 7, 8):
            pos = formation(n).expand(500, n, 2) + (torch.rand(500, n, 2, generator=gen) * 2 - 1) * jitter
            active = torch.ones(500, n, dtype=torch.bool)
            ids = torch.arange(n).expand(500, n)
            share = {}
            for kind, channels in (("rank", 2), ("map", map_channels(8))):
                sent = torch.zeros(500, n, channels)
                for _ in range(10):
                    obs = build_observation(pos, torch.zeros_like(pos), active, DEST, delta_obs, n_max=8, messages=sent)
                    if kind == "rank":
                        rank, size = relay_consensus(obs, 0, 8)
                        sent = torch.stack([rank, size], dim=-1).float()
                    else:
                        rank, size, table = relay_map(obs, 0, 8, ids)
                        sent = table.flatten(-2)
                share[kind] = float(((rank == global_rank(pos)).all(-1) & (size == n).all(-1)).float().mean())
            print(f"jitter ±{jitter} m, n={n}: rank relay {share['rank']:.0%}, map {share['map']:.0%}")


@torch.no_grad()
def final_states(path: str, agents: int | None) -> None:
    from consdecaf.policy import load_policy
    from training.env import EnvConfig, FormationEnv

    policy = load_policy(path)
    cfg = EnvConfig(**policy.env_config)
    n = agents or cfg.agents[0]
    env = FormationEnv(cfg, num_envs=200, seed=777)
    obs = env.reset(n_agents=n)
    for _ in range(cfg.episode_length - 1):
        mean, message, _, _ = policy.model(obs)
        obs, *_ = env.step((mean * policy.action_scale).clamp(-cfg.accel_limit, cfg.accel_limit), message)
    model, active = policy.model, env.state.active
    if model.relay:
        rank, size, _ = model._relayed(obs)
    else:
        rank, size = local_rank(obs), obs.visible.sum(-1) + 1
    ok = ((rank == global_rank(env.state.pos, active)) | ~active).all(-1) & ((size == n) | ~active).all(-1)
    formed = env.formation_metrics(obs)[0] < cfg.formed_tol
    print(f"{path}, {n} agents, final step of 200 episodes: ranks and size consistent in {ok.float().mean():.0%}; "
          f"formed {formed[ok].float().mean():.0%} of those, {formed[~ok].float().mean():.0%} of the others")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", help="policy file: report its final states instead")
    parser.add_argument("--agents", type=int, default=None)
    parser.add_argument("--delta-obs", type=float, default=2.0)
    args = parser.parse_args()
    final_states(args.policy, args.agents) if args.policy else jittered(args.delta_obs)


if __name__ == "__main__":
    main()
