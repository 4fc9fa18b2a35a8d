from dataclasses import asdict

import pytest
import torch

from consdecaf.cli import main
from consdecaf.models import ModelConfig, build_model
from consdecaf.policy import load_policy, save_policy
from training.distill import DistillConfig, DistillError, collect_replay, distill, load_teachers
from training.env import EnvConfig, FormationEnv

TINY = ModelConfig(hidden=16, message_size=8, distance_code=4, heads=2)


def _teacher(tmp_path, n, algo="consmac", seed=0, model=TINY, **env):
    torch.manual_seed(seed + n)
    net = build_model(algo, 8, model)
    with torch.no_grad():  # an untrained net's action head is ~0 (gain 0.01): give it something to teach
        for p in net.parameters():
            p.add_(0.2 * torch.randn_like(p))
    cfg = asdict(EnvConfig(agents=(n, n), episode_length=20, **env))
    path = tmp_path / f"{algo}_n{n}.pt"
    save_policy(path, net, algo, cfg, action_scale=cfg["accel_limit"])
    return str(path)


@pytest.mark.parametrize("algo", ["consmac", "mappo"])
def test_distillation_reduces_mse_and_student_loads(tmp_path, algo):
    teachers = {n: _teacher(tmp_path, n, algo) for n in (5, 6)}
    cfg = DistillConfig(teachers=teachers, sizes=(5, 6), steps_per_teacher=600, num_envs=8, iterations=300,
                        batch=100, lr=2e-3)
    out = tmp_path / "student.pt"
    result = distill(cfg, str(out), progress_bar=False)
    assert result["loss_last_100"] < 0.7 * result["loss_first_100"]
    assert result["final"]["action_mse"] < 0.5 * result["initial"]["action_mse"]
    student = load_policy(out)  # the same path as teachers
    assert student.algo == algo and student.env_config["agents"] == [5, 6]
    if algo == "mappo":
        assert result["final"]["h_mse"] == 0.0


def test_replay_holds_zero_padded_teacher_inputs(tmp_path):
    teacher = load_policy(_teacher(tmp_path, 5))
    replay = collect_replay(teacher, 5, 200, num_envs=4, seed=0)
    assert replay["active"].shape[1] == 8  # N_max slots
    assert replay["active"].sum(-1).eq(5).all()
    assert replay["active"].sum() >= 200
    inactive = ~replay["active"]
    assert torch.all(replay["own"][inactive] == 0) and torch.all(replay["own_message"][inactive] == 0)
    assert torch.all(replay["u"][inactive] == 0)


def test_teacher_and_student_see_identical_inputs_for_a_5_agent_state(tmp_path):
    teacher = load_policy(_teacher(tmp_path, 5))
    student = build_model("consmac", 8, TINY)
    env = FormationEnv(EnvConfig(**{**teacher.env_config}), num_envs=3, seed=1)
    obs = env.reset(n_agents=5)
    assert teacher.n_max == student.n_max == env.n_max
    assert torch.equal(teacher.model.encode_observation(obs), student.encode_observation(obs))


def test_bad_inputs(tmp_path):
    t5, t6 = _teacher(tmp_path, 5), _teacher(tmp_path, 6)
    with pytest.raises(DistillError, match="no teacher for n=7"):
        load_teachers(DistillConfig(teachers={5: t5, 6: t6}, sizes=(5, 6, 7)))
    other = _teacher(tmp_path, 6, model=ModelConfig(hidden=32, message_size=8, distance_code=4, heads=2))
    with pytest.raises(DistillError, match="incompatible: model config"):
        load_teachers(DistillConfig(teachers={5: t5, 6: other}, sizes=(5, 6)))
    far = _teacher(tmp_path, 6, algo="consmac", delta_obs=2.0)
    with pytest.raises(DistillError, match="incompatible: delta_obs"):
        load_teachers(DistillConfig(teachers={5: t5, 6: far}, sizes=(5, 6)))
    with pytest.raises(DistillError, match="trained for n=6"):
        load_teachers(DistillConfig(teachers={5: t6}, sizes=(5,)))
    with pytest.raises(DistillError, match="empty replay"):
        distill(DistillConfig(teachers={5: t5}, sizes=(5,), steps_per_teacher=0), str(tmp_path / "s.pt"), False)


def test_cli_one_line_errors(tmp_path, capsys):
    t5 = _teacher(tmp_path, 5)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a policy")
    assert main(["distill", t5, "--sizes", "5,6", "--out", str(tmp_path / "s.pt")]) == 2
    assert "no teacher for n=6" in capsys.readouterr().err
    assert main(["distill", str(junk), "--out", str(tmp_path / "s.pt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "junk.pt" in err[0]
    assert not (tmp_path / "s.pt").exists()


def test_cli_end_to_end(tmp_path, capsys):
    teachers = [_teacher(tmp_path, n) for n in (5, 6)]
    out = tmp_path / "student.pt"
    assert main(["distill", *teachers, "--sizes", "5,6", "--steps-per-teacher", "300", "--iterations", "20",
                 "--num-envs", "4", "--eval-episodes", "4", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "student written" in text and "teacher success" in text
    assert load_policy(out).algo == "consmac"


def test_dropout_replay_is_labelled_by_the_teacher_of_the_current_size(tmp_path):
    from training.distill import collect_dropout_replay
    from training.rollout import observation_from

    teachers = {n: load_policy(_teacher(tmp_path, n, "mappo")) for n in (5, 6, 7, 8)}
    replay = collect_dropout_replay(teachers, tuples=8 * 6 * 40, num_envs=6, seed=0, interval=10)
    sizes = replay["active"].sum(-1)
    assert set(sizes.tolist()) == {5, 6, 7, 8}   # 8 -> 7 -> 6 -> 5, one drone every 10 steps
    for n, teacher in teachers.items():
        rows = sizes == n
        obs = observation_from({k: v[rows] for k, v in replay.items()}, teacher.message_size)
        with torch.no_grad():
            mean = teacher.model(obs)[0]
        torch.testing.assert_close(replay["u"][rows], mean)
    cfg = DistillConfig(teachers={n: _teacher(tmp_path, n, "mappo") for n in (5, 6, 7, 8)}, steps_per_teacher=400,
                        num_envs=4, iterations=20, batch=100, dropout_steps=400, dropout_interval=10)
    result = distill(cfg, str(tmp_path / "s.pt"), progress_bar=False)
    assert load_policy(tmp_path / "s.pt").provenance["dropout_steps"] == 400 and result["train_s"] >= 0
    with pytest.raises(DistillError, match="dropout_interval"):
        collect_dropout_replay(teachers, 10, 2, 0, interval=0)


def test_dagger_rounds_label_the_students_own_flight_with_the_teacher(tmp_path):
    from training.distill import collect_replay
    from training.rollout import observation_from

    teacher = load_policy(_teacher(tmp_path, 5, "mappo"))
    (tmp_path / "other").mkdir()
    student = load_policy(_teacher(tmp_path / "other", 5, "mappo", seed=7)).model   # another network flies
    flown = collect_replay(teacher, 5, tuples=5 * 30, num_envs=4, seed=0, flyer=student)
    own = collect_replay(teacher, 5, tuples=5 * 30, num_envs=4, seed=0)
    obs = observation_from(flown, teacher.message_size)
    with torch.no_grad():
        torch.testing.assert_close(flown["u"], teacher.model(obs)[0])   # labels: the teacher's
        assert not torch.allclose(flown["u"], student(obs)[0])
    assert not torch.allclose(flown["own"], own["own"])               # states: where the student went
    cfg = DistillConfig(teachers={n: _teacher(tmp_path, n, "mappo") for n in (5, 6)}, sizes=(5, 6),
                        steps_per_teacher=300, num_envs=4, iterations=20, batch=100, dagger_rounds=2,
                        dagger_steps=120, dagger_iterations=10)
    result = distill(cfg, str(tmp_path / "s.pt"), progress_bar=False)
    assert [d["round"] for d in result["dagger"]] == [1, 2]
    assert load_policy(tmp_path / "s.pt").provenance["dagger_rounds"] == 2
    with pytest.raises(DistillError, match="DAgger"):
        distill(DistillConfig(teachers=cfg.teachers, sizes=(5, 6), steps_per_teacher=300, dagger_rounds=1,
                              dagger_steps=0), str(tmp_path / "t.pt"), False)


def test_message_term_teaches_the_student_its_teachers_code(tmp_path):
    from training.rollout import observation_from

    teachers = {n: _teacher(tmp_path, n) for n in (5, 6)}
    teacher = load_policy(teachers[5])
    replay = collect_replay(teacher, 5, 200, num_envs=4, seed=0)
    with torch.no_grad():  # the stored label is the teacher's own next message (its learned part)
        said = teacher.model(observation_from(replay, teacher.message_size))[1]
    torch.testing.assert_close(replay["m"], said[..., :teacher.model.learned_size])
    runs = {}
    for m_coef in (0.0, 1.0):
        cfg = DistillConfig(teachers=teachers, sizes=(5, 6), steps_per_teacher=600, num_envs=8, iterations=300,
                            batch=100, lr=2e-3, m_coef=m_coef, dropout_steps=300, dropout_interval=5)
        runs[m_coef] = distill(cfg, str(tmp_path / f"s{m_coef}.pt"), progress_bar=False)
    assert runs[1.0]["final"]["message_mse"] < 0.5 * runs[1.0]["initial"]["message_mse"]
    assert runs[1.0]["final"]["message_mse"] < 0.5 * runs[0.0]["final"]["message_mse"]   # eq. 17 alone does not
    assert load_policy(tmp_path / "s1.0.pt").provenance["m_coef"] == 1.0


def test_replays_hold_whole_episodes_every_size_and_the_late_steps(tmp_path):
    """Issue #22.5: collection stopped once enough tuples were stored across synchronised episodes,
    so a replay kept only the first steps of each: no late steps, no small swarm after drop-outs."""
    from training.distill import collect_dropout_replay

    teachers = {n: load_policy(_teacher(tmp_path, n, "mappo")) for n in (5, 6, 7, 8)}
    # drop-out schedule 8 -> 5, 10 steps per size: 40-step episodes holding 260 tuples each. Enough
    # for 2 whole episodes, asked of 8 parallel ones (the old rule stopped after ~8 steps, all at 8)
    replay = collect_dropout_replay(teachers, tuples=2 * 260, num_envs=8, seed=0, interval=10)
    sizes = replay["active"].sum(-1)
    assert set(sizes.tolist()) == {5, 6, 7, 8}
    assert replay["step"].max() == 39 and sizes[replay["step"] >= 30].eq(5).all()
    # every step of the episode equally often, so every size holds a quarter of the swarm steps
    assert torch.bincount(replay["step"]).unique().tolist() == [2]
    assert replay["active"].sum() >= 2 * 260
    # fixed size, 20-step episodes: 3 episodes' worth, asked of 16 parallel ones
    fixed = collect_replay(teachers[8], 8, tuples=3 * 8 * 20, num_envs=16, seed=0)
    assert fixed["active"].sum() >= 3 * 8 * 20
    late = fixed["step"] >= 10                     # the second half of the episode
    assert late.float().mean() == 0.5 and fixed["step"].max() == 19
    # more tuples than num_envs episodes: several rounds of episodes, still every step alike
    many = collect_replay(teachers[5], 5, tuples=5 * 20 * 5, num_envs=2, seed=0)
    assert torch.bincount(many["step"]).unique().tolist() == [6]   # 3 rounds of 2 episodes


def test_the_classical_controller_teaches_a_student_of_another_network(tmp_path, capsys):
    """Under the classical controller (no network of its own) the student is named; its labels are
    the controller's accelerations clipped to the limit, on every size, beyond 8 drones too."""
    from consdecaf.policy import load_policy as load

    cfg = DistillConfig(teachers={10: "classical:n_max=10"}, sizes=(10,), steps_per_teacher=400, num_envs=2,
                        iterations=30, batch=100, student_algo="mappo_relay",
                        student_model={"hidden": 16, "relay_map": True, "match_hint": True})
    teacher = load_teachers(cfg)[10]
    replay = collect_replay(teacher, 10, 400, num_envs=2, seed=0)
    limit = teacher.accel_limit
    assert replay["active"].sum(-1).eq(10).all() and replay["u"].abs().max() <= limit + 1e-6
    assert (replay["u"].abs() > limit - 1e-6).any()          # PD saturates far from its point: clipped
    grown = EnvConfig(**teacher.env_config).for_swarm(10)
    assert replay["step"].max() == grown.episode_length - 1 > 200   # the scenario grown for 10 drones
    result = distill(cfg, str(tmp_path / "s.pt"), progress_bar=False)
    student = load(tmp_path / "s.pt")
    assert student.algo == "mappo_relay" and student.n_max == 10 and student.model.config.hidden == 16
    assert student.env_config["agents"] == [10, 10] and result["final"]["h_mse"] == 0.0
    with pytest.raises(DistillError, match="name the student"):
        load_teachers(DistillConfig(teachers={10: "classical"}, sizes=(10,)))
    with pytest.raises(DistillError, match="every size or none"):
        load_teachers(DistillConfig(teachers={5: "classical", 6: _teacher(tmp_path, 6)}, sizes=(5, 6),
                                    student_algo="mappo_relay"))
    with pytest.raises(DistillError, match="would not hear"):   # no map: it cannot read the teacher's messages
        distill(DistillConfig(teachers={6: "classical"}, sizes=(6,), steps_per_teacher=50, num_envs=1,
                              student_algo="mappo_relay", student_model={"hidden": 16}), str(tmp_path / "x.pt"), False)
    assert not (tmp_path / "x.pt").exists()
    preset = tmp_path / "p.toml"
    preset.write_text("[model]\nhidden = 16\nrelay_map = true\nmatch_hint = true\n")
    assert main(["distill", "classical", "--sizes", "6", "--student", "mappo_relay", "--student-config", str(preset),
                 "--steps-per-teacher", "200", "--iterations", "10", "--num-envs", "2", "--eval-episodes", "2",
                 "--out", str(tmp_path / "c.pt")]) == 0
    assert "teacher success" in capsys.readouterr().out
    assert main(["distill", "classical", "--sizes", "6", "--student-config", str(preset),
                 "--out", str(tmp_path / "d.pt")]) == 2
    assert "name it too" in capsys.readouterr().err
