"""Run under ``torchrun --nproc_per_node 2``: one MAPPO update on identical data, data-parallel and
in one process, compared (tests/test_distributed.py).

Every rank collects the same rollout of 8 episodes (same seeds). The one-process update takes all
8; the data-parallel update gives rank r episodes 4r..4r+3 and averages the gradients across the
ranks. With a full-batch minibatch, a fixed swarm size (every rank's masked means have the same
denominator) and no per-minibatch advantage normalisation (a rank's own statistics), the averaged
gradient is the one-process gradient: equal up to float32 summation order. A rank's own half,
not averaged, is the control: its gradient differs. Writes the measured differences as JSON to
the path given.
"""

from __future__ import annotations

import copy
import json
import sys

import torch

from consdecaf.models import Critic, ModelConfig, build_model
from training import distributed, mappo
from training.config import TrainConfig
from training.env import EnvConfig, FormationEnv
from training.rollout import collect


def main(path: str) -> None:
    torch.set_num_threads(1)
    ranks, device = distributed.setup("cpu")
    cfg = TrainConfig(num_envs=8, epochs=2, minibatches=1,
                      env=EnvConfig(n_max=5, agents=(5, 5), episode_length=12),
                      model=ModelConfig(hidden=32, message_size=16, distance_code=8))
    torch.manual_seed(0)
    env = FormationEnv(cfg.env, num_envs=cfg.num_envs, seed=0)
    model = build_model(cfg.algo, env.n_max, cfg.model)
    critic = Critic(env.state_size, cfg.model.hidden)
    sigma = torch.tensor(cfg.sigma_start)
    steps, _ = collect(env, model, critic, sigma, cfg.action_scale, cfg.reward_scale)

    def run(norm, data, sync, stats=mappo.mean_std):
        m, c = copy.deepcopy(model), copy.deepcopy(critic)
        opt = torch.optim.Adam([*m.parameters(), *c.parameters()], lr=cfg.lr, eps=1e-5)
        grads = []

        def hook(params):
            if sync is not None:
                sync(params)
            grads.append(torch.cat([p.grad.reshape(-1) for p in params if p.grad is not None]).clone())

        mappo.update(m, c, opt, data, cfg, lambda: sigma, norm, sync_gradients=hook, advantage_stats=stats)
        return m, c, norm, grads

    one = run(mappo.ValueNorm(), steps, None)
    half = cfg.num_envs // ranks.world
    mine = slice(ranks.rank * half, (ranks.rank + 1) * half)
    shard = {k: (v[mine] if k == "last_value" else v[:, mine]) for k, v in steps.items()}
    dp = run(distributed.DistributedValueNorm(), shard, lambda ps: distributed.average_gradients(ps, ranks.world),
             distributed.global_mean_std)
    distributed.check_in_sync([dp[0], dp[1]], device)   # raises unless every rank holds the same weights
    alone = run(mappo.ValueNorm(), shard, None)           # the control: a rank's half, not averaged

    def flat(m, c):
        return torch.cat([p.detach().reshape(-1) for p in [*m.parameters(), *c.parameters()]])

    g1, g2 = one[3], dp[3]
    result = {
        "rank": ranks.rank, "world": ranks.world, "steps": len(g1),
        "grad_rel_diff": [float((a - b).norm() / a.norm()) for a, b in zip(g1, g2)],
        "unsynced_grad_rel_diff": float((g1[0] - alone[3][0]).norm() / g1[0].norm()),
        "param_max_abs_diff": float((flat(*one[:2]) - flat(*dp[:2])).abs().max()),
        "param_max_abs_change": float((flat(*one[:2]) - flat(model, critic)).abs().max()),
        "value_norm_diff": float(max((a - b).abs().max() for a, b in zip(one[2].buffers(), dp[2].buffers()))),
    }
    if ranks.main:
        with open(path, "w") as f:
            json.dump(result, f)
    distributed.teardown()


if __name__ == "__main__":
    main(sys.argv[1])
