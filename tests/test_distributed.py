"""Data-parallel training under ``torchrun`` (training/distributed.py, docs/training.md): gloo on
CPU with 2 processes; the CUDA path where a GPU is present."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from training import distributed

ROOT = Path(__file__).resolve().parent.parent
TINY = """num_envs = 8
updates = 3
epochs = 2
minibatches = 2
eval_every = 3
eval_episodes = 4
checkpoint_every = 1
[env]
n_max = 5
agents = [4, 5]
episode_length = 20
[model]
hidden = 32
message_size = 16
distance_code = 8
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun(nproc: int, *args, timeout: float = 400) -> subprocess.CompletedProcess:
    """``torchrun --nproc_per_node nproc ARGS`` on a free rendezvous port, one CPU thread each."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(nproc),
           "--master_addr", "127.0.0.1", "--master_port", str(_free_port()), *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                          env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT)))


def test_one_process_without_torchrun_is_rank_0_of_1_with_the_runs_seed(monkeypatch):
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    ranks, device = distributed.setup("cpu")
    assert (ranks.rank, ranks.world, ranks.main, ranks.parallel, device.type) == (0, 1, True, False, "cpu")
    seeds = [distributed.rank_seed(7, r) for r in range(4)]
    assert seeds[0] == 7 and len(set(seeds)) == 4 and seeds == [distributed.rank_seed(7, r) for r in range(4)]


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cuda_without_a_gpu_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "consdecaf.cli", "train", "--device", "cuda", "--updates", "1",
                        "--num-envs", "2", "--out", str(tmp_path / "run"), "--no-progress"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip() == ("consdecaf train: error: device 'cuda', but torch sees no CUDA GPU here "
                                f"(torch {torch.__version__}); use --device cpu")


@pytest.mark.slow
def test_two_ranks_average_to_the_one_process_gradient_on_identical_data(tmp_path):
    r = torchrun(2, ROOT / "tests" / "dp_check.py", tmp_path / "dp.json")
    assert r.returncode == 0, r.stdout + r.stderr
    d = json.loads((tmp_path / "dp.json").read_text())
    assert d["world"] == 2 and d["steps"] == 2
    # float32 sums in another order differ by ~1e-7 relative; a rank's own half differs by far more
    assert max(d["grad_rel_diff"]) < 1e-5 < 1e-2 < d["unsynced_grad_rel_diff"], d
    # after two Adam steps of up to lr = 1e-4 each, the weights agree to 1e-6
    assert d["param_max_abs_diff"] < 1e-6 < 1e-5 < d["param_max_abs_change"], d
    assert d["value_norm_diff"] < 1e-7, d


@pytest.mark.slow
def test_torchrun_trains_with_two_ranks_rank_0_writes_and_resume_needs_the_same_ranks(tmp_path):
    (tmp_path / "tiny.toml").write_text(TINY)
    out = tmp_path / "run"
    cli = ["-m", "consdecaf.cli", "train", "--config", tmp_path / "tiny.toml", "--out", out, "--no-progress"]
    r = torchrun(2, *cli)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("best evaluation (update 3)") == 1, r.stdout   # rank 0 alone reports
    rows = (out / "metrics.csv").read_text().splitlines()
    assert [ln.split(",")[0] for ln in rows[1:]] == ["1", "2", "3"]
    assert rows[1].split(",")[1] == "720"   # the whole run's: 8 episodes x 20 steps x 4.5 agents (4 to 5)
    ckpt = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert ckpt["world"] == 2 and len(ckpt["ranks"]) == 2
    assert not torch.equal(ckpt["ranks"][0]["env"], ckpt["ranks"][1]["env"])   # each rank its own episodes
    # (every checkpoint also checked that both ranks held the same weights: it raises otherwise)
    r = torchrun(2, *cli[:-1], "--resume", "--updates", 5, "--no-progress")
    assert r.returncode == 0, r.stdout + r.stderr
    rows = (out / "metrics.csv").read_text().splitlines()
    assert [ln.split(",")[0] for ln in rows[1:]] == ["1", "2", "3", "4", "5"]
    r = subprocess.run([sys.executable, "-m", "consdecaf.cli", "train", "--resume", "--out", str(out), "--updates", "6"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and r.stderr.strip() == (
        f"consdecaf train: error: {out}/checkpoint.pt was written by 2 process(es), this run has 1: "
        "resume with the same number (torchrun --nproc_per_node)"), r.stderr


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU on this machine")
def test_cuda_training_one_process_and_under_torchrun_with_nccl(tmp_path):
    """The GPU path: environments, rollout buffers, networks and evaluation on the device; under
    torchrun the process group is NCCL (one rank per GPU)."""
    (tmp_path / "tiny.toml").write_text(TINY)
    r = subprocess.run([sys.executable, "-m", "consdecaf.cli", "train", "--config", str(tmp_path / "tiny.toml"),
                        "--device", "cuda", "--out", str(tmp_path / "one"), "--no-progress"],
                       capture_output=True, text=True, timeout=400, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    ranks = min(2, torch.cuda.device_count())
    r = torchrun(ranks, "-m", "consdecaf.cli", "train", "--config", tmp_path / "tiny.toml", "--device", "cuda",
                 "--out", tmp_path / "dp", "--no-progress")
    assert r.returncode == 0, r.stdout + r.stderr
    assert len((tmp_path / "dp" / "metrics.csv").read_text().splitlines()) == 4
    assert (tmp_path / "dp" / "policy.pt").exists()
