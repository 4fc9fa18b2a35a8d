"""The training loop: rollout → MAPPO update → log → evaluate → checkpoint, resumable.

Writes under ``cfg.out``: ``config.toml`` (the full config), ``metrics.csv`` (one row per update),
TensorBoard events in ``tb/``, ``checkpoint.pt`` (atomic, every ``checkpoint_every`` updates:
weights, optimiser, value-norm statistics, config, RNG states, progress), ``best.pt`` (the policy
with the best evaluation so far) and ``final.pt`` (the last policy). ``policy.pt`` is the file to
use: a copy of ``best.pt`` (or ``final.pt`` when no evaluation ran).

Under ``torchrun`` the same loop runs on every rank, data-parallel (``training.distributed``): each
rank collects ``num_envs / world`` episodes, the gradients are averaged across ranks, and only
rank 0 evaluates and writes.
"""

from __future__ import annotations

import csv
import math
import os
import shutil
import sys
import time
from pathlib import Path

import torch
from torch import nn

from consdecaf.models import Critic, build_model
from consdecaf.policy import atomic_save, policy_dict
from training import distributed, mappo
from training.config import TrainConfig, config_from_dict
from training.env import FormationEnv
from training.evaluate import better, evaluate
from training.rollout import collect

CSV_FIELDS = ("update", "agent_steps", "wall_s", "sigma", "return", "success", "metric", "hd",
              "distance_to_destination", "policy_loss", "value_loss", "aux_loss", "entropy", "approx_kl",
              "clipfrac", "eval_success", "eval_return", "eval_collisions", "eval_hd")


class ResumeError(RuntimeError):
    pass


def _sigma(cfg: TrainConfig, log_std: nn.Parameter | None, progress: float, device=None):
    if log_std is not None:
        return lambda: log_std.exp()
    value = cfg.sigma_start + (cfg.sigma_end - cfg.sigma_start) * min(1.0, progress)
    return lambda: torch.tensor(value, device=device)


def _init_weights(cfg: TrainConfig, env, model, critic, value_norm, log_std) -> None:
    """Load ``cfg.init_from`` into a fresh run (fine-tuning). A training checkpoint gives the actor,
    critic, value-norm statistics and log-std; a policy file the actor only. The algorithm and the
    network config must match; the scenario ([env]) may differ, e.g. another delta_obs."""
    from dataclasses import asdict

    from consdecaf.policy import read_policy_file

    path = Path(cfg.init_from)
    policy = read_policy_file(path)  # validates: one clear line for a missing or foreign file
    if policy["algo"] != cfg.algo or int(policy["n_max"]) != env.n_max:
        raise ResumeError(f"init_from {path}: a {policy['algo']} network for n_max {policy['n_max']}, "
                          f"this run trains {cfg.algo} for n_max {env.n_max}")
    theirs, ours = policy["model_config"], asdict(cfg.model)
    differ = sorted(k for k in ours if k in theirs and theirs[k] != ours[k])
    if differ:
        raise ResumeError(f"init_from {path}: network config differs in {', '.join(differ)} "
                          f"({', '.join(f'{k}={theirs[k]!r} there, {ours[k]!r} here' for k in differ)})")
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in policy["state_dict"].items()})
    data = torch.load(path, map_location="cpu", weights_only=True)
    if data.get("format") != "consdecaf-checkpoint":
        return  # a policy file: the critic starts fresh
    try:
        critic.load_state_dict(data["critic"])
    except RuntimeError:
        raise ResumeError(f"init_from {path}: its critic does not fit this run (per-agent values "
                          f"come with env.local_reward or env.local_collision > 0 on both sides)") from None
    if data.get("value_norm"):
        value_norm.load_state_dict(data["value_norm"])
    if log_std is not None and data["config"].get("sigma_mode") == "learned":
        log_std.data.copy_(data["log_std"])


def _write_toml(cfg: TrainConfig, path: Path) -> None:
    import tomli_w

    data = cfg.to_dict()
    path.write_text(tomli_w.dumps(data))


def _truncate_csv(path: Path, last_update: int) -> None:
    if not path.exists():
        return
    lines = path.read_text().splitlines(keepends=True)
    keep = lines[:1] + [ln for ln in lines[1:] if ln.split(",", 1)[0].isdigit() and int(ln.split(",", 1)[0]) <= last_update]
    path.write_text("".join(keep))


def _rng_state(env, device) -> dict:
    state = {"torch": torch.get_rng_state(), "env": env.generator.get_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict, env, device) -> None:
    torch.set_rng_state(state["torch"])
    env.generator.set_state(state["env"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def train(cfg: TrainConfig, resume: bool = False, progress_bar: bool = True, command: str = "",
          extend: tuple[str, ...] = ("updates", "time_budget_s")) -> dict:
    """Train; returns the best evaluation metrics (or the last training stats).

    On ``resume`` the checkpoint's config is used, except the budget fields named in ``extend``,
    which are taken from ``cfg`` (the CLI passes only the ones given on the command line).
    Under torchrun every rank calls this (see the module docstring)."""
    torch.set_num_threads(cfg.threads)
    ranks, device = distributed.setup(cfg.device)
    try:
        return _train(cfg, resume, progress_bar and ranks.main, command, extend, ranks, device)
    finally:
        distributed.teardown()


def _train(cfg: TrainConfig, resume: bool, progress_bar: bool, command: str, extend: tuple[str, ...],
           ranks: distributed.Ranks, device: torch.device) -> dict:
    out = Path(cfg.out)
    ckpt_path = out / "checkpoint.pt"
    saved = None
    if resume:
        if not ckpt_path.is_file():
            raise ResumeError(f"nothing to resume: {ckpt_path} does not exist")
        try:
            saved = torch.load(ckpt_path, map_location="cpu", weights_only=True)
            old = config_from_dict(saved["config"])
        except Exception as exc:
            raise ResumeError(f"{ckpt_path} is not a readable training checkpoint ({type(exc).__name__})") from None
        if saved.get("world", 1) != ranks.world:
            raise ResumeError(f"{ckpt_path} was written by {saved.get('world', 1)} process(es), this run has "
                              f"{ranks.world}: resume with the same number (torchrun --nproc_per_node)")
        for name in extend:  # a resumed run may be extended
            setattr(old, name, getattr(cfg, name))
        old.out = cfg.out
        cfg = old
    if cfg.num_envs % ranks.world:
        raise ValueError(f"num_envs ({cfg.num_envs}) must be a multiple of the number of processes "
                         f"({ranks.world}): each rank runs num_envs / {ranks.world} of them")
    parallel = ranks.parallel
    if ranks.main:
        out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    seed = distributed.rank_seed(cfg.seed, ranks.rank)
    env = FormationEnv(cfg.env, num_envs=cfg.num_envs // ranks.world, seed=seed, device=device)
    model = build_model(cfg.algo, env.n_max, cfg.model).to(device)
    critic = Critic(env.state_size, cfg.model.hidden, env.n_max if env.per_agent_reward else None).to(device)
    norm_cls = distributed.DistributedValueNorm if parallel else mappo.ValueNorm
    value_norm = norm_cls().to(device)
    log_std = nn.Parameter(torch.full((2,), math.log(cfg.sigma_start), device=device)) if cfg.sigma_mode == "learned" else None
    params = list(model.parameters()) + list(critic.parameters()) + ([log_std] if log_std is not None else [])
    optimizer = torch.optim.Adam(params, lr=cfg.lr, eps=1e-5)
    start, elapsed_before, best = 0, 0.0, None
    if saved is not None:
        model.load_state_dict(saved["model"])
        critic.load_state_dict(saved["critic"])
        optimizer.load_state_dict(saved["optimizer"])
        value_norm.load_state_dict(saved["value_norm"])
        if log_std is not None:
            log_std.data.copy_(saved["log_std"])
        _set_rng_state(saved["ranks"][ranks.rank] if "ranks" in saved else saved["rng"], env, device)
        start, elapsed_before, best = saved["update"], saved["wall_s"], saved.get("best")
        if ranks.main:
            _truncate_csv(out / "metrics.csv", start)  # rows logged after the checkpoint are redone
    else:
        if cfg.init_from:
            _init_weights(cfg, env, model, critic, value_norm, log_std)
        if ranks.main and (out / "metrics.csv").exists():
            (out / "metrics.csv").unlink()
        if seed != cfg.seed:   # the other ranks' action noise: their own (rank 0 draws what one process does)
            torch.manual_seed(seed)
    modules = [model, critic, value_norm]
    sync = None
    if parallel:
        distributed.broadcast_parameters(modules)   # one start for all: rank 0's
        if log_std is not None:
            torch.distributed.broadcast(log_std.data, 0)
        sync = lambda ps: distributed.average_gradients(ps, ranks.world)  # noqa: E731
    writer = csv_file = rows = bar = None
    if ranks.main:
        _write_toml(cfg, out / "config.toml")
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"))
        new_csv = not (out / "metrics.csv").exists()
        csv_file = open(out / "metrics.csv", "a", newline="")
        rows = csv.DictWriter(csv_file, fieldnames=CSV_FIELDS)
        if new_csv:
            rows.writeheader()
    provenance = {"command": command, "seed": cfg.seed, "algo": cfg.algo, "processes": ranks.world}

    def save_policy(path, metrics):
        atomic_save(policy_dict(model, cfg.algo, cfg.to_dict()["env"], cfg.action_scale, metrics,
                                {**provenance, "update": update + 1, "wall_s": wall()}), path)

    def checkpoint():
        rng = _rng_state(env, device)
        every = distributed.gather(rng) if parallel else [rng]   # a collective: every rank calls it
        if parallel:
            distributed.check_in_sync(modules, device)
        if not ranks.main:
            return
        atomic_save({"format": "consdecaf-checkpoint", "config": cfg.to_dict(), "update": update + 1,
                     "wall_s": wall(), "model": model.state_dict(), "critic": critic.state_dict(),
                     "optimizer": optimizer.state_dict(),
                     "value_norm": value_norm.state_dict(),
                     "log_std": log_std.detach().clone() if log_std is not None else torch.zeros(2),
                     "rng": rng, "world": ranks.world, **({"ranks": every} if ranks.world > 1 else {}),
                     "best": best, "policy": policy_dict(model, cfg.algo, cfg.to_dict()["env"], cfg.action_scale,
                                                         {}, provenance)}, ckpt_path)

    t0 = time.time()
    wall = lambda: elapsed_before + time.time() - t0  # noqa: E731
    agents_per_step = cfg.num_envs * (sum(cfg.env.agents) / 2)
    if progress_bar:
        from tqdm import tqdm

        bar = tqdm(total=cfg.updates, initial=start, desc=f"{cfg.algo}", file=sys.stderr, dynamic_ncols=True)
    stats: dict = {}
    update = start - 1
    for update in range(start, cfg.updates):
        progress = update / max(cfg.updates, 1)
        if cfg.time_budget_s:
            progress = max(progress, wall() / cfg.time_budget_s)
        if parallel:   # one schedule for all ranks: rank 0's clock
            progress = distributed.from_main(progress, device)
        sigma_fn = _sigma(cfg, log_std, progress, device)
        steps, stats = collect(env, model, critic, sigma_fn().detach(), cfg.action_scale, cfg.reward_scale)
        losses = mappo.update(model, critic, optimizer, steps, cfg, sigma_fn, value_norm, sync_gradients=sync,
                              advantage_stats=distributed.global_mean_std if parallel else mappo.mean_std)
        if parallel:
            stats, losses = distributed.mean_over_ranks(stats, device), distributed.mean_over_ranks(losses, device)
        row = {"update": update + 1, "agent_steps": int((update + 1) * cfg.env.episode_length * agents_per_step),
               "wall_s": round(wall(), 2), "sigma": float(sigma_fn().detach().mean()), **stats, **losses}
        out_of_time = bool(cfg.time_budget_s) and wall() >= cfg.time_budget_s
        if parallel:
            out_of_time = bool(distributed.from_main(out_of_time, device))
        last = out_of_time or update + 1 == cfg.updates
        if ranks.main and cfg.eval_every and ((update + 1) % cfg.eval_every == 0 or last):
            ev = evaluate(model, cfg.env, cfg.action_scale, cfg.eval_episodes, seed=cfg.seed + 10_000, device=device)
            row.update(eval_success=ev["success_rate"], eval_return=ev["return"], eval_collisions=ev["collisions"],
                       eval_hd=ev["final_hd"])
            if better(ev, best):
                best = {**ev, "update": update + 1}
                save_policy(out / "best.pt", best)
        if ranks.main:
            for k, v in row.items():
                if isinstance(v, (int, float)) and k != "update":
                    writer.add_scalar(k, v, update + 1)
            rows.writerow({k: (round(v, 5) if isinstance(v, float) else v) for k, v in row.items() if k in CSV_FIELDS})
            csv_file.flush()
        if bar is not None:
            bar.update(1)
            bar.set_postfix(ret=f"{stats['return']:.0f}", succ=f"{stats.get('success', 0):.2f}",
                            hd=f"{stats.get('hd', math.nan):.2f}",
                            best=f"{best['success_rate']:.2f}" if best else "-")
        if (update + 1) % max(cfg.checkpoint_every, 1) == 0:
            checkpoint()
        if out_of_time:
            break
    if bar is not None:
        bar.close()
    checkpoint()
    if ranks.main:
        save_policy(out / "final.pt", {**stats, "update": update + 1})
        shutil.copyfile(out / "best.pt" if (out / "best.pt").exists() else out / "final.pt", out / ".policy.tmp")
        os.replace(out / ".policy.tmp", out / "policy.pt")
        writer.close()
        csv_file.close()
    return (best or stats) if ranks.main else stats   # rank 0 evaluates; the others know only their stats
