import json
import subprocess
import sys

import pytest

from consdecaf.cli import _glue_negative_lists, build_parser, main


def test_help_is_instant_and_lists_commands():
    out = subprocess.run([sys.executable, "-m", "consdecaf.cli", "--help"], capture_output=True, text=True,
                         check=True).stdout
    assert "formations" in out and "bench" in out
    # --help must not import torch or the simulator
    code = ("import sys; from consdecaf.cli import build_parser; build_parser(); "
            "print(any(m in sys.modules for m in ('torch', 'pybullet', 'sitl_sim.sim')))")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


def test_command_table_matches_modules():
    import argparse
    import importlib

    from consdecaf.cli import COMMANDS

    for name, (module, help_text) in COMMANDS.items():
        parser = argparse.ArgumentParser()
        sub = parser.add_subparsers()
        importlib.import_module(f"consdecaf.commands.{module}").register(sub)
        assert list(sub.choices) == [name]
        assert sub._choices_actions[0].help == help_text, name


def test_a_value_list_that_starts_with_a_minus_is_the_options_value():
    argv = ["fly", "--origin", "-35.36,149.16,584", "--fence", "-3,-4,10", "--guard", "-1", "--altitude", "2"]
    assert _glue_negative_lists(argv) == ["fly", "--origin=-35.36,149.16,584", "--fence=-3,-4,10",
                                          "--guard", "-1", "--altitude", "2"]
    args = build_parser("fly").parse_args(_glue_negative_lists(argv))
    assert (args.origin, args.fence, args.guard) == ("-35.36,149.16,584", "-3,-4,10", -1.0)


def test_formations_plot(tmp_path, capsys):
    path = tmp_path / "shapes.png"
    assert main(["formations", "--plot", str(path)]) == 0
    assert path.stat().st_size > 1000
    assert "wedge" in capsys.readouterr().out


def test_formations_shapes_and_sizes_up_to_64(tmp_path, capsys):
    path = tmp_path / "grid.png"
    assert main(["formations", "--shape", "grid,wedge", "--sizes", "9,64", "--plot", str(path)]) == 0
    out = capsys.readouterr().out
    assert "n=64 64-grid" in out and "n=9 9-wedge" in out and path.stat().st_size > 1000
    assert main(["formations", "--shape", "star"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown formation shape 'star'" in err[0]


def test_eval_classical_beyond_eight_drones_scales_the_scenario_and_takes_a_shape(capsys):
    assert main(["eval", "classical", "--agents", "9", "--shape", "wedge", "--episodes", "1",
                 "--episode-length", "5", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["shape"] == "wedge" and result["agents"] == 9
    assert result["spawn_half_width_m"] == pytest.approx(2.0 * (9 / 8) ** 0.5) and result["episode_length"] == 5
    assert main(["eval", "classical", "--agents", "9", "--episodes", "1", "--episode-length", "3",
                 "--spawn-half-width", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["spawn_half_width_m"] == 2.0


def test_formations_bad_size_is_one_line(capsys):
    assert main(["formations", "--sizes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "n must be" in err[0]


def test_bench_env_json(capsys):
    assert main(["bench", "env", "--num-envs", "1,8", "--seconds", "0.05", "--repeats", "1",
                 "--no-compile", "--no-vmas", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert [r["num_envs"] for r in rows] == [1, 8] and all(r["eager_env_steps_s"] > 0 for r in rows)


def test_default_vehicle_ports_are_px4_s_up_to_40_drones_then_follow_the_client_ports():
    from sitl_sim.cli import UsageError, vehicle_base

    assert vehicle_base(14540, 1) == vehicle_base(14540, 40) == 14580
    for n in (41, 64, 200):
        base = vehicle_base(14540, n)
        assert base == 14540 + n       # the first port after the clients' 14540 .. 14540 + n - 1
    assert vehicle_base(14540, 64, 20000) == 20000
    with pytest.raises(UsageError, match="--base-port 14604"):
        vehicle_base(14540, 64, 14580)
    with pytest.raises(UsageError):
        vehicle_base(14540, 8, 14535)  # 14535..14542 against 14540..14547
    assert vehicle_base(14540, 8, 14532) == 14532  # 14532..14539: clear


def test_bench_sim_json_and_port_ranges_that_do_not_overlap(capsys):
    from sitl_sim.bench import _free_bases

    for n in (8, 64):  # 64 drones from 14540 and 14580 would overlap
        vehicle, client = _free_bases(n)
        assert vehicle >= client + n or client >= vehicle + n
    assert main(["bench", "sim", "--drones", "2", "--seconds", "0.2", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)[0]
    assert row["drones"] == 2 and row["rtf_mavlink"] > 0 and row["drones_flying"] == 2


def test_bench_train_with_a_config_file(tmp_path, capsys):
    """The preset path: relay, per-agent critic (local reward) and the file's sizes are what is timed."""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text('num_envs = 2\nepochs = 1\nminibatches = 1\n[env]\nn_max = 4\nagents = [3, 3]\n'
                   'episode_length = 5\nlocal_reward = 5.0\n[model]\nhidden = 8\nmessage_size = 8\n'
                   'distance_code = 4\nheads = 2\nrelay_rank = true\n')
    assert main(["bench", "train", "--algo", "consmac,mappo_relay", "--config", str(cfg), "--updates", "1",
                 "--repeats", "2", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["algo"] for r in rows] == ["mappo", "consmac", "mappo_relay"]
    assert all(r["num_envs"] == 2 and r["hidden"] == 8 and r["agent_samples_per_s"] > 0 for r in rows)
    assert rows[0]["ratio_vs_mappo"] == 1.0 and rows[0]["update_cost_vs_mappo"] == 1.0
    # every algorithm measured once per round, each ratio against the MAPPO of its own round
    assert all(len(r["rounds"]) == 2 for r in rows)
    for i in range(2):
        mappo, consmac = rows[0]["rounds"][i], rows[1]["rounds"][i]
        assert consmac["ratio_vs_mappo"] == consmac["agent_samples_per_s"] / mappo["agent_samples_per_s"]
    assert main(["bench", "train", "--config", str(cfg), "--updates", "1", "--repeats", "2"]) == 0
    table = capsys.readouterr().out
    assert "medians of 2 rounds" in table and "consmac" in table
    assert main(["bench", "train", "--config", str(cfg), "--repeats", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--repeats >= 1" in err[0]
    cfg.write_text("num_envs = 0\n")
    assert main(["bench", "train", "--config", str(cfg), "--updates", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "num_envs must be >= 1" in err[0]


def test_a_command_started_with_sigint_ignored_still_takes_ctrl_c():
    """A shell starts background jobs with SIGINT ignored; `consdecaf` listens again, so SIGINT
    ends a command started from a script (here: one that would wait 30 s) with exit code 130."""
    import signal
    import subprocess
    import sys

    code = ("import os, signal, sys, threading\n"
            "from consdecaf import cli\n"
            "threading.Timer(0.5, lambda: os.kill(os.getpid(), signal.SIGINT)).start()\n"
            "cli._listen_for_sigint()\n"
            "import time\n"
            "try:\n"
            "    time.sleep(30)\n"
            "except KeyboardInterrupt:\n"
            "    sys.exit(130)\n")
    proc = subprocess.run([sys.executable, "-c", code], preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 130, proc.stderr
