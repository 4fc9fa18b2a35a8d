"""Data-parallel training under ``torchrun``: one process per rank, the gradients averaged.

    torchrun --nproc_per_node 2 -m consdecaf.cli train --config P.toml --out runs/x   # gloo on CPU
    torchrun --nproc_per_node 4 -m consdecaf.cli train --device cuda ...             # NCCL, GPU k per rank k

Each rank runs its own ``num_envs / world`` environments (``num_envs`` stays the number of episodes
per update of the whole run, so a config means the same budget on any number of processes), with
seeds of its own derived from the run's seed (:func:`rank_seed`; rank 0 keeps the run's seed, so a
one-process run under torchrun draws what a plain one does). Every rank starts from the same
weights (rank 0's, broadcast) and takes the same optimiser steps: after each minibatch's backward
pass the gradients are summed across ranks and divided by the world size (:func:`average_gradients`,
before the joint gradient clip, which therefore sees the averaged gradient), and the value
normaliser's statistics are those of every rank's returns together (:class:`DistributedValueNorm`),
and so are those each minibatch's advantages are normalised with (:func:`global_mean_std`). What
stays per rank: the minibatch order (with one minibatch per epoch, a data-parallel update is the
one-process update of the whole batch, within float rounding: tests/dp_check.py). Only rank 0 writes (config, metrics, TensorBoard, checkpoints,
evaluations, policies); the metrics are averaged over the ranks.

Outside torchrun (no ``RANK`` / ``WORLD_SIZE`` in the environment) nothing here runs: one process,
no process group, the trainer unchanged.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from training.mappo import ValueNorm


@dataclass(frozen=True)
class Ranks:
    """This process's place in the run."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """The rank that writes (0)."""
        return self.rank == 0

    @property
    def parallel(self) -> bool:
        """A process group is up (launched by torchrun, even with one process)."""
        return dist.is_available() and dist.is_initialized()


def launched() -> bool:
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def setup(device: str) -> tuple[Ranks, torch.device]:
    """Join the run's process group when launched by torchrun — NCCL for a CUDA device (rank k on
    GPU ``LOCAL_RANK``), gloo on CPU — and return this rank and its device. Without torchrun: rank
    0 of 1 on ``device``. ValueError (one line) for a device this machine has not."""
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r}, but torch sees no CUDA GPU here (torch {torch.__version__}); "
                         "use --device cpu")
    if not launched():
        return Ranks(), dev
    ranks = Ranks(int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), int(os.environ.get("LOCAL_RANK", 0)))
    if dev.type == "cuda":
        if dev.index is None:
            if ranks.local_rank >= torch.cuda.device_count():
                raise ValueError(f"rank {ranks.rank} has local rank {ranks.local_rank}, but this machine has "
                                 f"{torch.cuda.device_count()} GPU(s): one process per GPU (--nproc_per_node)")
            dev = torch.device("cuda", ranks.local_rank)
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return ranks, dev


def teardown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def rank_seed(seed: int, rank: int) -> int:
    """The seed of rank ``rank``'s environments and action noise: the run's seed on rank 0, a
    different well-mixed one on every other rank (numpy's ``SeedSequence`` of ``(seed, rank)``)."""
    if rank == 0:
        return seed
    import numpy as np

    return int(np.random.SeedSequence([seed, rank]).generate_state(1, np.uint32)[0])


def broadcast_parameters(modules, src: int = 0) -> None:
    """Every rank takes rank ``src``'s parameters and buffers."""
    for module in modules:
        for t in [*module.parameters(), *module.buffers()]:
            dist.broadcast(t.data, src)


def average_gradients(params, world: int) -> None:
    """Sum every parameter's gradient over the ranks (one all-reduce of one flat buffer) and divide
    by ``world``: the gradient of the mean loss over all ranks' minibatches, when they are of one
    size. Parameters without a gradient keep none (Adam then leaves them alone, as it would in one
    process); every rank has gradients for the same parameters, as it runs the same model code."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= world
    offset = 0
    for g in grads:
        g.copy_(flat[offset:offset + g.numel()].view_as(g))
        offset += g.numel()


def global_mean_std(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and unbiased standard deviation of every rank's ``x`` together (one all-reduce of the
    sums), as ``training.mappo.mean_std`` gives them for the whole batch in one process."""
    moments = torch.stack([x.sum(), x.square().sum(), x.new_tensor(float(x.numel()))]).double()
    dist.all_reduce(moments)
    n = moments[2]
    mean = moments[0] / n.clamp_min(1.0)
    var = (moments[1] - n * mean * mean) / (n - 1.0).clamp_min(1.0)
    return mean.to(x.dtype), var.clamp_min(0.0).sqrt().to(x.dtype)


class DistributedValueNorm(ValueNorm):
    """:class:`training.mappo.ValueNorm` whose running statistics are updated with the mean and
    mean square of every rank's targets together (weighted by their counts), so that every rank
    normalises with the same statistics, those one process would have over the whole batch."""

    def update(self, x: torch.Tensor) -> None:
        moments = torch.stack([x.sum(), x.square().sum(), x.new_tensor(float(x.numel()))]).double()
        dist.all_reduce(moments)
        count = moments[2].clamp_min(1.0)
        self.update_moments((moments[0] / count).to(x.dtype), (moments[1] / count).to(x.dtype))


def mean_over_ranks(values: dict, device) -> dict:
    """The mean of each float in ``values`` over the ranks (the logged statistics of one update)."""
    keys = sorted(k for k, v in values.items() if isinstance(v, float))
    if not keys:
        return dict(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    t /= dist.get_world_size()
    return {**values, **dict(zip(keys, t.tolist()))}


def from_main(value: float, device) -> float:
    """Rank 0's ``value`` on every rank (decisions of the run, like its progress or its end)."""
    t = torch.tensor([float(value)], dtype=torch.float64, device=device)
    dist.broadcast(t, 0)
    return float(t.item())


def gather(obj) -> list:
    """Every rank's ``obj`` (picklable), in rank order, on every rank."""
    out = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out


def check_in_sync(modules, device) -> None:
    """RuntimeError unless every rank holds exactly rank 0's parameters (they take the same steps
    from the same start: any difference is a bug, not noise)."""
    flat = torch.cat([p.detach().reshape(-1) for m in modules for p in m.parameters()])
    reference = flat.clone()
    dist.broadcast(reference, 0)
    same = torch.tensor([float(torch.equal(flat, reference))], device=device)
    dist.all_reduce(same, op=dist.ReduceOp.MIN)
    if same.item() != 1.0:
        raise RuntimeError("the ranks' parameters differ: data-parallel training went out of step")
