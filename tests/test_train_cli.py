"""The real CLI: train → eval → --resume → plot, and bad input giving one clear line each."""

import json

import pytest
import torch

from consdecaf.cli import main
from consdecaf.policy import load_policy

TINY = ["--n-max", "4", "--agents", "3", "--num-envs", "4", "--episode-length", "6", "--hidden", "8",
        "--message-size", "8", "--distance-code", "4", "--heads", "2", "--eval-every", "1",
        "--eval-episodes", "3", "--checkpoint-every", "1", "--no-progress"]


def one_error_line(capsys, code):
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "error" in err[0], err
    return err[0]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "consmac"
    assert main(["train", "--algo", "consmac", "--updates", "2", "--out", str(out), *TINY]) == 0
    return out


def test_train_writes_policy_checkpoint_metrics_and_events(run_dir):
    for name in ("policy.pt", "best.pt", "final.pt", "checkpoint.pt", "metrics.csv", "config.toml"):
        assert (run_dir / name).is_file(), name
    assert list((run_dir / "tb").glob("events.out.tfevents.*"))
    assert len((run_dir / "metrics.csv").read_text().strip().splitlines()) == 3  # header + 2 updates
    data = torch.load(run_dir / "policy.pt", weights_only=True)
    assert data["format"] == "consdecaf-policy" and data["algo"] == "consmac"
    policy = load_policy(run_dir / "policy.pt")
    assert policy.n_max == 4 and policy.message_size == 8


def test_eval_json_reports_the_protocol_metrics(run_dir, capsys):
    capsys.readouterr()
    assert main(["eval", str(run_dir / "policy.pt"), "--episodes", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("return", "success_rate", "time_to_form_s", "distance_per_agent_m", "collisions"):
        assert key in result
    assert main(["eval", str(run_dir), "--episodes", "2", "--agents", "2"]) == 0
    assert "success rate" in capsys.readouterr().out
    assert main(["eval", str(run_dir), "--episodes", "2", "--guard", "0.4", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["guard_m"] == 0.4
    assert main(["eval", str(run_dir), "--episodes", "2", "--episode-length", "9"]) == 0
    assert "2 episodes of 9 steps" in capsys.readouterr().out
    code = main(["eval", str(run_dir), "--episodes", "2", "--accel-lag", "-1"])
    assert "accel_lag must be a time constant >= 0" in one_error_line(capsys, code)
    code = main(["eval", str(run_dir), "--episodes", "2", "--episode-length", "0"])
    assert "--episode-length must be >= 1" in one_error_line(capsys, code)
    code = main(["eval", str(run_dir), "--episodes", "2", "--guard", "-0.4"])
    assert "--guard: separation guard needs min_separation > 0" in one_error_line(capsys, code)


def test_resume_continues_from_the_checkpoint(run_dir):
    assert main(["train", "--resume", "--updates", "3", "--out", str(run_dir), "--no-progress"]) == 0
    rows = (run_dir / "metrics.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"]
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["update"] == 3


def test_resume_redoes_rows_logged_after_the_checkpoint(tmp_path):
    out = tmp_path / "run"
    args = ["train", "--algo", "mappo", "--out", str(out), *TINY]
    assert main([*args, "--updates", "2", "--checkpoint-every", "5"]) == 0  # final checkpoint at 2
    with open(out / "metrics.csv", "a") as fh:
        fh.write("3,0,0\n")  # a row written after the checkpoint, then the process was killed
    assert main(["train", "--resume", "--updates", "3", "--out", str(out), "--no-progress"]) == 0
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"] and rows[-1] != "3,0,0"


def test_resume_with_only_a_time_budget_keeps_the_runs_update_count(tmp_path):
    """Extending the wall-clock budget must not cap the run at the default --updates."""
    out = tmp_path / "run"
    assert main(["train", "--algo", "mappo", "--out", str(out), *TINY, "--updates", "2",
                 "--time-budget-s", "1000"]) == 0
    data = torch.load(out / "checkpoint.pt", weights_only=True)
    data["config"]["updates"] = 4  # as if it had been started with --updates 4 and killed at 2
    torch.save(data, out / "checkpoint.pt")
    assert main(["train", "--resume", "--time-budget-s", "2000", "--out", str(out), "--no-progress"]) == 0
    data = torch.load(out / "checkpoint.pt", weights_only=True)
    assert data["update"] == 4 and data["config"]["time_budget_s"] == 2000 and data["config"]["updates"] == 4


def test_plot_curves_writes_png(run_dir, tmp_path):
    out = tmp_path / "curves.png"
    assert main(["plot", "curves", str(run_dir), "--metric", "return", "--out", str(out)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_plot_summary_reads_the_first_evaluation_at_the_threshold(tmp_path, capsys):
    run = tmp_path / "consmac_s3"
    run.mkdir()
    (run / "config.toml").write_text('algo = "consmac"\nseed = 3\n')
    rows = ["update,wall_s,return,eval_success,eval_collisions",
            "10,60,-5,0.0,0.5", "15,90,-4,,", "20,120,-3,0.92,0.25", "30,180,-2,0.88,0.1", "35,210,-1,,"]
    (run / "metrics.csv").write_text("\n".join(rows) + "\n")
    capsys.readouterr()
    assert main(["plot", "summary", str(run)]) == 0
    row = capsys.readouterr().out.strip().splitlines()[-1]
    assert row == "| consmac_s3 | consmac | 3 | 35 | 3.5 | 20, 2.0 | 88%, 0.10 (update 30) |"
    (tmp_path / "kept_metrics.csv").write_text((run / "metrics.csv").read_text())  # a copy kept under docs/
    assert main(["plot", "summary", str(tmp_path / "kept_metrics.csv")]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == "| kept | ? | ? | 35 | 3.5 | 20, 2.0 | 88%, 0.10 (update 30) |"
    assert main(["plot", "summary", str(run), "--threshold", "0.95"]) == 0
    assert "| never |" in capsys.readouterr().out
    code = main(["plot", "summary", str(run), "--threshold", "90"])
    assert "--threshold must be a success rate between 0 and 1" in one_error_line(capsys, code)
    code = main(["plot", "summary", str(tmp_path / "missing")])
    assert "no metrics.csv" in one_error_line(capsys, code)


def test_policy_step_for_a_single_drone(run_dir):
    policy = load_policy(run_dir / "policy.pt")
    policy.reset()
    accel, message = policy.step([0.0, 0.0], [0.0, 0.0], [[0.5, 0.2]], [[0.0, 0.0]], [[0.1] * 8], [0.0, 10.0])
    assert accel.shape == (2,) and abs(accel).max() <= policy.accel_limit
    assert message.shape == (8,)
    accel2, _ = policy.step([0.0, 0.0], [0.0, 0.0], [], [], None, [0.0, 10.0])  # nobody in range
    assert accel2.shape == (2,)


def test_unknown_algo_is_one_line(tmp_path, capsys):
    code = main(["train", "--algo", "qmix", "--out", str(tmp_path / "x"), *TINY])
    assert "unknown algo 'qmix'" in one_error_line(capsys, code)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("text, message", [("gravity = 9.8\n", "unknown config field 'gravity'"),
                                           ("[env]\ndelta_obs = 'far'\n", "delta_obs must be float"),
                                           ("updates = 2.5\n", "updates must be int"),
                                           ("updates = [\n", "not valid TOML")])
def test_bad_config_file_is_one_line(tmp_path, capsys, text, message):
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    code = main(["train", "--config", str(cfg), "--out", str(tmp_path / "x"), *TINY])
    assert message in one_error_line(capsys, code)
    assert not (tmp_path / "x").exists()


def test_corrupt_and_truncated_checkpoints_are_one_line_and_untouched(run_dir, tmp_path, capsys):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a policy")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((run_dir / "policy.pt").read_bytes()[:300])
    not_policy = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, not_policy)
    for path in (garbage, truncated, not_policy, tmp_path / "missing.pt"):
        before = path.read_bytes() if path.exists() else None
        line = one_error_line(capsys, main(["eval", str(path), "--episodes", "2"]))
        assert str(path) in line
        assert (path.read_bytes() if path.exists() else None) == before


def test_resume_from_corrupt_checkpoint_is_one_line(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "checkpoint.pt").write_bytes(b"\x00" * 64)
    code = main(["train", "--resume", "--out", str(out), "--no-progress"])
    assert "not a readable training checkpoint" in one_error_line(capsys, code)
    assert (out / "checkpoint.pt").read_bytes() == b"\x00" * 64
    code = main(["train", "--resume", "--out", str(tmp_path / "none"), "--no-progress"])
    assert "nothing to resume" in one_error_line(capsys, code)


def test_init_from_starts_a_new_run_from_another_runs_weights(run_dir, tmp_path):
    """Fine-tuning in another scenario: the actor, critic and value norm come from the source run; with
    a vanishing learning rate one update leaves them where they were."""
    out = tmp_path / "finetune"
    assert main(["train", "--algo", "consmac", "--updates", "1", "--out", str(out), *TINY, "--delta-obs", "1.5",
                 "--lr", "1e-12", "--init-from", str(run_dir / "checkpoint.pt")]) == 0
    source = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    tuned = torch.load(out / "checkpoint.pt", weights_only=True)
    assert tuned["update"] == 1 and tuned["config"]["env"]["delta_obs"] == 1.5
    for part in ("model", "critic"):
        for name, value in source[part].items():
            assert torch.allclose(tuned[part][name].float(), value.float(), atol=1e-6), (part, name)
    beta = 0.999  # the running value statistics went on from the source's (a fresh one would be 1 - beta)
    assert torch.isclose(tuned["value_norm"]["debias"], source["value_norm"]["debias"] * beta + (1 - beta))
    # a policy file gives the actor only
    out2 = tmp_path / "from_policy"
    assert main(["train", "--algo", "consmac", "--updates", "1", "--out", str(out2), *TINY, "--lr", "1e-12",
                 "--init-from", str(run_dir / "policy.pt")]) == 0
    assert torch.allclose(torch.load(out2 / "final.pt", weights_only=True)["state_dict"]["executor.weight"],
                          torch.load(run_dir / "policy.pt", weights_only=True)["state_dict"]["executor.weight"])


def test_init_from_a_different_network_is_one_line(run_dir, tmp_path, capsys):
    args = ["train", "--updates", "1", "--out", str(tmp_path / "x"), *TINY, "--init-from", str(run_dir / "checkpoint.pt")]
    code = main([*args, "--algo", "mappo"])
    assert "a consmac network for n_max 4, this run trains mappo" in one_error_line(capsys, code)
    code = main([*args[:-2], "--algo", "consmac", "--hidden", "16", "--init-from", str(run_dir / "checkpoint.pt")])
    assert "network config differs in hidden" in one_error_line(capsys, code)
    code = main([*args[:-2], "--algo", "consmac", "--init-from", str(tmp_path / "missing.pt")])
    assert "no such policy file" in one_error_line(capsys, code)
    assert not (tmp_path / "x" / "checkpoint.pt").exists()


def test_plot_label_joins_several_config_fields():
    from training.plots import _label

    config = {"algo": "mappo_relay", "env": {"local_reward": 5.0}, "model": {"hidden": 128}}
    assert _label(config, "algo") == "mappo_relay"
    assert _label(config, "algo,local_reward,hidden") == "mappo_relay, local_reward=5.0, hidden=128"
    assert _label(config, "nope") == "?"
    assert _label({"algo": "mappo", "env": {}}, "local_reward") == "0.0"  # a run older than the field


def test_every_config_field_has_its_docstring_as_help(capsys):
    """``field_docs`` reads each field's docstring (several lines joined into one) from the source;
    ``consdecaf train --help`` shows it whole beside the default."""
    from dataclasses import fields

    from training.config import SECTIONS, field_docs

    for cls in SECTIONS.values():
        docs = field_docs(cls)
        assert set(docs) == {f.name for f in fields(cls)}, cls.__name__
        assert all(doc and "\n" not in doc and "  " not in doc for doc in docs.values()), cls.__name__
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "``relay_rank``'s relayed size overcounts a moving swarm); a deviation from the paper" in text
    assert "--ce-epochs INT epochs of each update that train the CE module" in text
    assert "(default 0.0)" in text
