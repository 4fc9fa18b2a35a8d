from dataclasses import asdict
from pathlib import Path

import pytest
import torch

from consdecaf.cli import main
from consdecaf.models import ModelConfig, build_model
from consdecaf.policy import load_policy, save_policy
from training.env import EnvConfig
from training.experiments.adaptive import adaptive_run

TINY = ModelConfig(hidden=16, message_size=8, distance_code=4, heads=2)


def _policy(tmp_path, algo="consmac", name="p.pt"):
    torch.manual_seed(0)
    path = tmp_path / name
    save_policy(path, build_model(algo, 8, TINY), algo, asdict(EnvConfig(agents=(5, 8))), action_scale=0.5)
    return path


def test_adaptive_schedule_removes_one_per_interval_never_below_five(tmp_path):
    res = adaptive_run(load_policy(_policy(tmp_path)), episodes=6, interval=10)
    n = res["n_active"]  # (T, E)
    assert n.shape == (40, 6)
    for t in range(40):
        step = t + 1
        expected = max(5, 8 - step // 10)
        assert torch.all(n[t] == expected), (step, n[t])
    assert [s["agents"] for s in res["segments"]] == [8, 7, 6, 5]
    assert torch.all(res["reward"] <= 0)  # -HD, best possible 0


def test_adaptive_cli_writes_results(tmp_path, capsys):
    a, b = _policy(tmp_path, "consmac", "a.pt"), _policy(tmp_path, "mappo", "b.pt")
    out = tmp_path / "results"
    assert main(["experiment", "adaptive", "--consdecaf", str(a), "--mappo-af", str(b), "--episodes", "4",
                 "--interval", "10", "--out", str(out)]) == 0
    for f in ("adaptive.csv", "adaptive_summary.csv", "adaptive_summary.md", "adaptive.png"):
        assert (out / f).stat().st_size > 0
    assert "MAPPO-AF" in (out / "adaptive_summary.md").read_text()
    assert main(["experiment", "adaptive", "--consdecaf", str(a), "--episodes", "2", "--interval", "10",
                 "--guard", "0.4", "--out", str(tmp_path / "guarded")]) == 0
    # without --mappo-af the shipped MAPPO-AF student is the baseline; 'none' leaves it out
    assert "MAPPO-AF" in (tmp_path / "guarded" / "adaptive_summary.md").read_text()
    assert main(["experiment", "adaptive", "--consdecaf", str(a), "--mappo-af", "none", "--episodes", "2",
                 "--interval", "10", "--out", str(tmp_path / "alone")]) == 0
    assert "MAPPO-AF" not in (tmp_path / "alone" / "adaptive_summary.md").read_text()
    assert main(["experiment", "adaptive", "--consdecaf", str(a), "--guard", "-1", "--out", str(tmp_path / "x")]) == 2
    assert "--guard: separation guard needs" in capsys.readouterr().err


def test_table2_smoke(tmp_path):
    out, runs = tmp_path / "results", tmp_path / "runs"
    args = ["experiment", "table2", "--sizes", "5", "--runs-dir", str(runs), "--out", str(out), "--updates", "1",
            "--episodes", "4", "--set", "num_envs=4", "--set", "model.hidden=16", "--set", "eval_every=0",
            "--set", "env.episode_length=20"]
    assert main(args) == 0
    text = (out / "table2.md").read_text()
    assert "oracle" in text and "paper HD" in text
    row = (out / "table2.csv").read_text().splitlines()
    assert row[0].startswith("n,") and row[1].startswith("5,")
    assert (runs / "hd_n5" / "policy.pt").exists() and (runs / "ptp_n5" / "policy.pt").exists()
    assert "New contacts per episode" in text and "hd_contacts" in row[0]
    # each metric trained with its model of the recipe (presets/table2.toml)
    from consdecaf.policy import load_policy
    hd, ptp = load_policy(runs / "hd_n5" / "policy.pt"), load_policy(runs / "ptp_n5" / "policy.pt")
    assert hd.model.config.match_hint and hd.model.config.relay_map and not hd.model.config.agent_id
    assert ptp.model.config.agent_id and not ptp.model.config.match_hint
    assert hd.env_config["local_collision"] == ptp.env_config["local_collision"] == 4.0
    # a second run reuses the trained policies, here behind the separation guard
    assert main(args[:-8] + ["--no-train", "--guard", "0.4"]) == 0
    assert (out / "table2.md").read_text().startswith("Every policy flown behind the separation guard keeping 0.4 m")


def test_table2_bad_metrics_is_one_line(tmp_path, capsys):
    assert main(["experiment", "table2", "--metrics", "hd,slots", "--runs-dir", str(tmp_path), "--no-train",
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--metrics must be" in err[0] and not (tmp_path / "out").exists()


def test_table2_bad_guard_is_one_line(tmp_path, capsys):
    assert main(["experiment", "table2", "--sizes", "5", "--runs-dir", str(tmp_path), "--no-train",
                 "--out", str(tmp_path), "--guard", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--guard" in err[0]


def test_table2_missing_runs_is_one_line(tmp_path, capsys):
    assert main(["experiment", "table2", "--sizes", "5", "--runs-dir", str(tmp_path), "--no-train",
                 "--out", str(tmp_path)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_adaptive_named_policies(tmp_path):
    a, b = _policy(tmp_path, "consmac", "a.pt"), _policy(tmp_path, "mappo", "b.pt")
    out = tmp_path / "results"
    assert main(["experiment", "adaptive", "--policy", f"first={a}", "--policy", f"second={b}",
                 "--episodes", "2", "--interval", "5", "--out", str(out)]) == 0
    text = (out / "adaptive_summary.md").read_text()
    assert "first" in text and "second" in text and "Cons-DecAF" not in text


REPO = Path(__file__).resolve().parents[1]


def test_the_package_ships_only_the_policies_its_commands_use_each_with_a_card():
    from consdecaf.policy import BUNDLED_DIR, BUNDLED_NAME, MAPPO_AF_NAME

    shipped = sorted(f.name for f in BUNDLED_DIR.iterdir() if not f.name.startswith("."))
    policies = {BUNDLED_NAME, MAPPO_AF_NAME, "consmac_n7_ce1.pt"}
    assert shipped == sorted(policies | {p.replace(".pt", ".md") for p in policies})


def test_a_missing_bundled_policy_is_one_clear_error_naming_it(tmp_path, monkeypatch):
    import consdecaf.policy as policy_module
    from consdecaf.policy import PolicyError, bundled_policy_path

    monkeypatch.setattr(policy_module, "BUNDLED_DIR", tmp_path)
    (tmp_path / "consmac_other.pt").write_bytes(b"")   # another .pt is never taken instead
    for name, missing in (("bundled", policy_module.BUNDLED_NAME), ("mappo_af_5to8.pt", "mappo_af_5to8.pt")):
        with pytest.raises(PolicyError) as err:
            bundled_policy_path(name)
        assert str(tmp_path / missing) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(PolicyError, match=policy_module.BUNDLED_NAME):
        load_policy("bundled")


@pytest.mark.slow
@pytest.mark.parametrize("name", [None, "docs/results/distill_consmac/policies/consdecaf_5to8.pt"])  # bundled; ConsMAC student
def test_bundled_policy_reproduces_its_recorded_evaluation(name):
    import math

    from consdecaf.policy import bundled_policy_path
    from training.evaluate import evaluate

    path = bundled_policy_path() if name is None else REPO / name
    policy = load_policy("bundled" if name is None else path)
    assert path.stat().st_size < 5_000_000
    recorded = policy.metrics
    env = EnvConfig(**policy.env_config)
    now = evaluate(policy.model, env, policy.action_scale, episodes=recorded["episodes"])
    # Deterministic on one machine, but another CPU's float kernels differ in the last bits and the
    # closed-loop episodes amplify that (one episode of 50 and a few % of HD between two CPUs), so
    # "reproduced" means within that noise: two episodes of success, 10 % of HD, 0.1 contacts and
    # 1 % of the return. A different or damaged policy misses these by far.
    episodes = recorded["episodes"]
    assert abs(now["success_rate"] - recorded["success_rate"]) <= 2 / episodes + 1e-6
    assert math.isclose(now["final_hd"], recorded["final_hd"], rel_tol=0.1)
    assert abs(now["collisions"] - recorded["collisions"]) <= 0.1 + 1e-6
    assert math.isclose(now["return"], recorded["return"], rel_tol=0.01)


def test_hd_over_time_size_and_match_diagnosis_run_on_a_map_policy(tmp_path, capsys, monkeypatch):
    """`scripts/hd_over_time.py --size --match-step` (the Table II diagnosis): a map-relaying policy
    with the match hint never overcounts the swarm, and the match report prints."""
    import runpy
    import sys

    cfg = ModelConfig(hidden=16, message_size=8, distance_code=4, heads=2, relay_map=True, match_hint=True)
    torch.manual_seed(0)
    path = tmp_path / "map.pt"
    save_policy(path, build_model("mappo_relay", 8, cfg), "mappo_relay",
                asdict(EnvConfig(agents=(7, 7), delta_obs=3.0, episode_length=30)), action_scale=2.0)
    monkeypatch.setattr(sys, "argv", ["hd_over_time.py", str(path), "--episodes", "3", "--size", "--match-step", "5"])
    with pytest.raises(SystemExit) as done:
        runpy.run_path("scripts/hd_over_time.py", run_name="__main__")
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert "step 5:" in out and "swarm-size estimate of the 7 drones" in out
    sizes = out.split("share over / under 7 at step:")[1].split()
    assert sizes[sizes.index("5:") + 1] == "0%"  # over, at step 5 and after
    assert all(sizes[i + 1] == "0%" for i, w in enumerate(sizes) if w.endswith(":") and w != "0:")
