"""Policy distillation (paper Sec. III-B, Algorithm 1 lines 16-21, eq. 17).

One teacher per swarm size ``n`` flies its own formation in ``FormationEnv`` (``n`` active agents
in ``n_max`` slots, so its local states are zero-padded to ``N_max`` by construction); every
active agent's step adds one ``<z, u, h>`` tuple to the replay memory ``R``: its local state (the
observation fields, including the messages it received), the teacher's action (the Gaussian mean)
and the teacher's attention output ``h``. A fresh student of the same architecture is then trained
by minimising ``||u - u_S||² + ||h - h_S||²`` over batches drawn from all teachers at once.
For plain MAPPO (the MAPPO-AF baseline) there is no ``h`` and only the action term remains.

Steps are stored as whole swarm steps (all ``n_max`` slots), because a received message is stored
as the sender's message plus the receiver's neighbour index, exactly as in training rollouts.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field, replace

import torch

from consdecaf.policy import PolicyError, load_policy, save_policy
from training.env import EnvConfig, FormationEnv
from consdecaf.observation import Observation
from training.rollout import OBS_FIELDS, observation_from


class DistillError(ValueError):
    """Bad distillation input (one clear line)."""


@dataclass
class DistillConfig:
    """A distillation run; defaults from the paper where it gives them."""

    teachers: dict[int, str] = field(default_factory=dict)  #: swarm size n -> teacher policy file
    sizes: tuple[int, ...] = (5, 6, 7, 8)  #: sizes the student must cover (a teacher for each)
    #: <z, u, h> tuples stored per teacher (paper: 60,000); at least this many, in whole episodes
    steps_per_teacher: int = 60_000
    num_envs: int = 64  #: most parallel episodes while collecting (fewer when fewer episodes are needed)
    lr: float = 2e-4  #: Adam learning rate (paper: 2e-4)
    batch: int = 500  #: tuples per batch (paper: 500), split evenly between teachers
    iterations: int = 3000  #: optimisation steps
    h_coef: float = 1.0  #: weight of the attention-output term ||h - h_S||² (eq. 17)
    #: weight of a message term ||m - m_S||² on the learned part of the next message (not in the
    #: paper; 0 = eq. 17). A student that speaks its own code hears, in flight, messages unlike
    #: the teachers' that its replay holds, and DAgger's teachers would label states from
    #: messages they never heard; imitating the message keeps both in the teachers' code
    m_coef: float = 0.0
    #: tuples collected on the drop-out schedule (largest size down to the smallest, one drone
    #: removed every ``dropout_interval`` steps), flown and labelled at every step by the teacher
    #: of the current swarm size; 0 = only the paper's fixed-size replay. Not in the paper: its
    #: replay never holds the states right after a drop-out, where the student must re-form.
    dropout_steps: int = 0
    dropout_interval: int = 100  #: steps between drop-outs in that replay (paper Fig. 5: 100)
    #: DAgger rounds after the first training (Ross et al. 2011; not in the paper): each round the
    #: student flies every replay's setting (each size, and the drop-out schedule when
    #: ``dropout_steps``) and the teacher of the current size labels the states it reaches; the
    #: tuples join that replay and training goes on. 0 = the teachers' flights only
    dagger_rounds: int = 0
    dagger_steps: int = 30_000  #: tuples added to each replay per DAgger round
    dagger_iterations: int = 5_000  #: optimisation steps after each DAgger round
    seed: int = 0  #: seed of collection, sampling and the student's initialisation
    threads: int = 1  #: torch CPU threads
    #: the student's network (``consdecaf.models.MODELS``); "" = its teachers'. Needed when the
    #: teacher is the classical controller, which has no network to copy
    student_algo: str = ""
    #: ``ModelConfig`` fields of that student (``[model]`` of a training preset); the formation's
    #: spacing and shape come from the teachers' scenario
    student_model: dict = field(default_factory=dict)


def _teacher_size(policy, path) -> int:
    lo, hi = policy.env_config.get("agents", (None, None))
    if lo != hi:
        raise DistillError(f"{path}: teacher was trained on {lo}..{hi} agents, not one fixed swarm size")
    return int(lo)


def load_teachers(cfg: DistillConfig) -> dict[int, object]:
    """Load and cross-check the teachers: same network, slots and range; one per size. The
    classical controller (``"classical"``, with options) teaches every size it is given for; its
    actions are clipped to the scenario's limit, as flight clips them, before they are labels."""
    from consdecaf.controllers import is_classical

    missing = [n for n in cfg.sizes if n not in cfg.teachers]
    if missing:
        raise DistillError(f"no teacher for n={', '.join(map(str, missing))} "
                           f"(sizes to cover: {', '.join(map(str, cfg.sizes))})")
    classical = {n for n in cfg.sizes if is_classical(cfg.teachers[n])}
    if classical and len(classical) != len(cfg.sizes):
        raise DistillError("the classical controller teaches every size or none: its scenario and network "
                           "cannot be mixed with learned teachers'")
    if classical and not cfg.student_algo:
        raise DistillError("the classical controller has no network to copy: name the student's (student_algo, "
                           "--student ALGO)")
    teachers = {}
    for n in cfg.sizes:
        if classical and teachers:   # one controller flies every size
            teachers[n] = next(iter(teachers.values()))
            continue
        try:
            policy = load_policy(cfg.teachers[n], fleet=max(cfg.sizes) if classical else None)
        except PolicyError as exc:
            raise DistillError(str(exc)) from None
        if classical:
            policy.model = ClippedActions(policy.model, policy.accel_limit / policy.action_scale)
        else:
            trained_n = _teacher_size(policy, cfg.teachers[n])
            if trained_n != n:
                raise DistillError(f"{cfg.teachers[n]}: given as the teacher for n={n} but trained for n={trained_n}")
        teachers[n] = policy
    ref_n = cfg.sizes[0]
    ref = teachers[ref_n]
    for n, policy in teachers.items():
        for what, a, b in (("network", policy.algo, ref.algo), ("n_max", policy.n_max, ref.n_max),
                           ("delta_obs", policy.delta_obs, ref.delta_obs),
                           ("accel_limit", policy.accel_limit, ref.accel_limit),
                           ("model config", policy.model.config, ref.model.config)):
            if a != b:
                raise DistillError(f"teachers are incompatible: {what} is {a!r} for n={n} but {b!r} for n={ref_n}")
    return teachers


class ClippedActions(torch.nn.Module):
    """A teacher whose action means are clipped to ``±limit`` (the classical controller's PD output is
    not bounded; flight clips it to the scenario's acceleration limit, so that is what it does)."""

    def __init__(self, model, limit: float):
        super().__init__()
        self.inner, self.limit = model, float(limit)
        self.n_max, self.message_size, self.learned_size = model.n_max, model.message_size, model.learned_size
        self.config = model.config

    def forward(self, obs: Observation, agent_index=None):
        mean, message, h, rest = self.inner(obs, agent_index)
        return mean.clamp(-self.limit, self.limit), message, h, rest


def build_student(cfg: DistillConfig, ref):
    """A fresh student: the teachers' network, or ``cfg.student_algo`` with ``cfg.student_model``, for
    the teachers' agent slots; ``DistillError`` when it cannot hear what they said."""
    from consdecaf.models import ModelConfig, build_model

    if not cfg.student_algo:
        return build_model(ref.algo, ref.n_max, ref.model.config), ref.algo
    env = ref.env_config
    try:
        config = ModelConfig(**cfg.student_model)
        config = replace(config, slot_spacing=float(env.get("spacing", 1.0)), slot_shape=env.get("shape", "default"))
        student = build_model(cfg.student_algo, ref.n_max, config)
    except (TypeError, ValueError) as exc:
        raise DistillError(f"student {cfg.student_algo}: {exc}") from None
    if student.message_size != ref.model.message_size:
        raise DistillError(f"student {cfg.student_algo} sends {student.message_size} numbers a message, its teachers "
                           f"{ref.model.message_size}: it would not hear what they said (with the classical "
                           "controller: relay_map = true and no learned messages)")
    return student, cfg.student_algo


class TeachersBySize(torch.nn.Module):
    """One network-like module over the per-size teachers: every swarm of the batch is acted on by
    the teacher of its current size (a switch on the true size, which no drone knows: for
    collecting data and for analysis). Same call and outputs as a model, ``h`` never None."""

    def __init__(self, teachers: dict[int, object]):
        super().__init__()
        self.sizes = sorted(teachers)
        self.nets = torch.nn.ModuleList(teachers[n].model for n in self.sizes)
        ref = teachers[self.sizes[-1]]
        self.n_max, self.message_size = ref.n_max, ref.message_size
        self.learned_size = ref.model.learned_size

    def forward(self, obs: Observation, agent_index=None):
        size = obs.active.sum(-1)
        mean = message = h = None
        for n, net in zip(self.sizes, self.nets):
            m_n, msg_n, h_n, _ = net(obs, agent_index)
            if h_n is None:
                h_n = m_n.new_zeros(*m_n.shape[:2], 0)
            if mean is None:
                mean, h = torch.zeros_like(m_n), torch.zeros_like(h_n)
                message = None if msg_n is None else torch.zeros_like(msg_n)
            rows = size == n
            mean[rows], h[rows] = m_n[rows], h_n[rows]
            if message is not None:
                message[rows] = msg_n[rows]
        return mean, message, h, None


def _schedule_sizes(env_cfg: EnvConfig, start: int) -> list[int]:
    """Active agents at each step ``0..episode_length-1`` of an episode that starts with ``start``:
    one fewer every ``dropout_interval`` steps (the drop at step ``t`` is seen from step ``t`` on),
    never below ``dropout_floor``."""
    c = env_cfg
    if not c.dropout_interval:
        return [start] * c.episode_length
    return [max(min(start, c.dropout_floor), start - t // c.dropout_interval) for t in range(c.episode_length)]


@torch.no_grad()
def _fly_and_store(model, env_cfg: EnvConfig, start: int, tuples: int, num_envs: int, seed: int,
                   action_scale: float, accel_limit: float, flyer=None) -> dict[str, torch.Tensor]:
    """Fly ``model`` over whole episodes of ``env_cfg`` (each starting with ``start`` agents) until
    at least ``tuples`` active agent-steps are stored, each labelled with ``model``'s action and
    ``h``; with ``flyer`` (DAgger) the flyer's actions and messages steer the swarm and ``model``
    only labels the states it reaches. Rows are whole swarm steps; ``step`` is each row's step of
    its episode.

    Whole episodes, not "stop when enough is stored": synchronised episodes stopped early keep only
    their first steps (a 60k replay of 64 eight-drone swarms ends at step 117 of 200, a drop-out
    replay never reaches 5 drones). The episodes needed are spread over at most ``num_envs``
    parallel ones, so every step of an episode is stored equally often, as it is flown."""
    per_episode = sum(_schedule_sizes(env_cfg, start))
    episodes = math.ceil(tuples / per_episode)
    rounds = math.ceil(episodes / num_envs)            # sequential batches of parallel episodes
    parallel = math.ceil(episodes / rounds)            # <= num_envs; overshoot < rounds episodes
    env = FormationEnv(env_cfg, num_envs=parallel, seed=seed)
    obs = env.reset(n_agents=start)
    store: dict[str, list] = {k: [] for k in (*OBS_FIELDS, "u", "h", "m", "step")}
    learned = model.learned_size  # the part of a message the student imitates (0: none)
    for _ in range(rounds * env_cfg.episode_length):   # finished episodes reset in step(), in sync
        label, said, h, _ = model(obs)
        mean, message = flyer(obs)[:2] if flyer is not None else (label, said)
        for k in OBS_FIELDS:
            v = getattr(obs, k)
            store[k].append(v if v is not None else obs.own.new_zeros(*obs.active.shape, model.message_size))
        store["u"].append(label)
        store["h"].append(h if h is not None else label.new_zeros(*label.shape[:2], 0))
        store["m"].append(said[..., :learned] if said is not None else label.new_zeros(*label.shape[:2], 0))
        store["step"].append(env.state.t.clone())
        obs, _, _, _ = env.step((mean * action_scale).clamp(-accel_limit, accel_limit), message)
    return {k: torch.cat(v) for k, v in store.items()}


def collect_replay(policy, n: int, tuples: int, num_envs: int, seed: int, flyer=None) -> dict[str, torch.Tensor]:
    """Fly ``policy`` with ``n`` agents over whole episodes until at least ``tuples`` agent-steps
    are stored (:func:`_fly_and_store`). With ``flyer`` (a model), the flyer flies and ``policy``
    labels (DAgger)."""
    if tuples < 1:
        raise DistillError(f"steps_per_teacher must be >= 1 (an empty replay teaches nothing), got {tuples}")
    env_cfg = EnvConfig(**{**policy.env_config, "dropout_interval": 0}).for_swarm(n)  # grown beyond 8 drones
    return _fly_and_store(policy.model, env_cfg, n, tuples, num_envs, seed, policy.action_scale,
                          policy.accel_limit, flyer)


def collect_dropout_replay(teachers: dict[int, object], tuples: int, num_envs: int, seed: int,
                           interval: int, flyer=None) -> dict[str, torch.Tensor]:
    """Fly the drop-out schedule ``max(teachers)`` → ``min(teachers)`` drones, each swarm steered
    (and its tuples labelled) by the teacher of its current size (:class:`TeachersBySize`); whole
    episodes of ``interval`` steps per size, as :func:`collect_replay`. With ``flyer`` the flyer
    steers and the teachers label."""
    if interval < 1:
        raise DistillError(f"dropout_interval must be >= 1 step, got {interval}")
    lo, hi = min(teachers), max(teachers)
    ref = teachers[hi]
    grown = EnvConfig(**{**ref.env_config, "dropout_interval": interval, "dropout_floor": lo}).for_swarm(hi)
    env_cfg = replace(grown, episode_length=interval * (hi - lo + 1))   # room as collect_replay's
    return _fly_and_store(TeachersBySize(teachers), env_cfg, hi, tuples, num_envs, seed, ref.action_scale,
                          ref.accel_limit, flyer)


def distillation_loss(student, batch: dict[str, torch.Tensor], h_coef: float,
                      m_coef: float = 0.0) -> tuple[torch.Tensor, dict]:
    """Eq. (17), averaged over the active agents of the batch, plus ``m_coef`` x the message MSE."""
    obs = observation_from(batch, student.message_size)
    mean, message, h, _ = student(obs)
    act = batch["active"].to(mean.dtype)
    count = act.sum().clamp_min(1.0)
    mse = lambda a, b: ((a - b).square().sum(-1) * act).sum() / count  # noqa: E731
    action_term = mse(mean, batch["u"])
    h_term = mse(h, batch["h"]) if h is not None and batch["h"].shape[-1] else mean.new_zeros(())
    target = batch.get("m")
    m_term = mse(message[..., :target.shape[-1]], target) if (
        message is not None and target is not None and target.shape[-1]) else mean.new_zeros(())
    loss = action_term + h_coef * h_term + m_coef * m_term
    return loss, {"action_mse": float(action_term.detach()), "h_mse": float(h_term.detach()),
                  "message_mse": float(m_term.detach())}


def distill(cfg: DistillConfig, out: str, progress_bar: bool = True, command: str = "") -> dict:
    """Collect the replay from every teacher, train the student, write ``out`` (a policy file)."""
    torch.set_num_threads(cfg.threads)
    if cfg.batch < len(cfg.sizes):
        raise DistillError(f"batch must hold at least one tuple per teacher, got {cfg.batch}")
    if cfg.iterations < 1:
        raise DistillError(f"iterations must be >= 1, got {cfg.iterations}")
    if cfg.dagger_rounds < 0 or (cfg.dagger_rounds and (cfg.dagger_steps < 1 or cfg.dagger_iterations < 1)):
        raise DistillError(f"DAgger needs rounds >= 0 and, with rounds, steps and iterations >= 1; got "
                           f"{cfg.dagger_rounds} rounds, {cfg.dagger_steps} steps, {cfg.dagger_iterations} iterations")
    teachers = load_teachers(cfg)
    t0 = time.time()
    replays = {n: collect_replay(p, n, cfg.steps_per_teacher, cfg.num_envs, cfg.seed + n) for n, p in teachers.items()}
    if cfg.dropout_steps:
        replays["dropout"] = collect_dropout_replay(teachers, cfg.dropout_steps, cfg.num_envs, cfg.seed + 99,
                                                    cfg.dropout_interval)
    collect_s = time.time() - t0
    ref = teachers[cfg.sizes[0]]
    torch.manual_seed(cfg.seed)
    student, algo = build_student(cfg, ref)
    optimizer = torch.optim.Adam(student.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    # swarm steps per batch: an equal share of the tuples for every teacher (and the drop-out replay)
    share = cfg.batch / len(replays)
    per_teacher = {n: max(1, round(share / n)) for n in cfg.sizes}
    if "dropout" in replays:
        per_teacher["dropout"] = max(1, round(share / float(replays["dropout"]["active"].sum(-1).float().mean())))

    def sample() -> dict[str, torch.Tensor]:
        parts = []
        for n, replay in replays.items():
            idx = torch.randint(len(replay["u"]), (per_teacher[n],), generator=gen)
            parts.append({k: v[idx] for k, v in replay.items()})
        return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}

    with torch.no_grad():
        first = distillation_loss(student, sample(), cfg.h_coef, cfg.m_coef)[1]
    history: list[float] = []

    def train(iterations: int, desc: str) -> None:
        bar = None
        if progress_bar:
            from tqdm import tqdm

            bar = tqdm(total=iterations, desc=desc, file=sys.stderr, dynamic_ncols=True)
        for it in range(iterations):
            loss, parts = distillation_loss(student, sample(), cfg.h_coef, cfg.m_coef)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            history.append(float(loss.detach()))
            if bar is not None:
                bar.update(1)
                if it % 20 == 0:
                    bar.set_postfix(loss=f"{loss.item():.4f}", u=f"{parts['action_mse']:.4f}", h=f"{parts['h_mse']:.3f}")
        if bar is not None:
            bar.close()

    train(cfg.iterations, "distill")
    dagger = []
    for r in range(1, cfg.dagger_rounds + 1):  # the student flies, the teachers label, the replays grow
        t_r = time.time()
        grown = {n: collect_replay(policy, n, cfg.dagger_steps, cfg.num_envs, cfg.seed + 1000 * r + n, flyer=student)
                 for n, policy in teachers.items()}
        if "dropout" in replays:
            grown["dropout"] = collect_dropout_replay(teachers, cfg.dagger_steps, cfg.num_envs,
                                                      cfg.seed + 1000 * r + 99, cfg.dropout_interval, flyer=student)
        for key, new in grown.items():
            replays[key] = {k: torch.cat([replays[key][k], new[k]]) for k in replays[key]}
        collect_r = time.time() - t_r
        collect_s += collect_r
        with torch.no_grad():
            before = distillation_loss(student, sample(), cfg.h_coef, cfg.m_coef)[1]  # on the grown replays
        train(cfg.dagger_iterations, f"dagger {r}/{cfg.dagger_rounds}")
        dagger.append({"round": r, "collect_s": round(collect_r, 1), "action_mse_before": before["action_mse"]})
    student.eval()
    with torch.no_grad():
        last = distillation_loss(student, sample(), cfg.h_coef, cfg.m_coef)[1]
    env_config = {**ref.env_config, "agents": [min(cfg.sizes), max(cfg.sizes)]}
    metrics = {"initial": first, "final": last, "collect_s": round(collect_s, 1),
               "train_s": round(time.time() - t0 - collect_s, 1),
               "loss_first_100": sum(history[:100]) / len(history[:100]),
               "loss_last_100": sum(history[-100:]) / len(history[-100:])}
    if dagger:
        metrics["dagger"] = dagger
    save_policy(out, student, algo, env_config, ref.action_scale, metrics,
                {"command": command, "seed": cfg.seed, "teachers": {str(n): str(p) for n, p in cfg.teachers.items()},
                 "steps_per_teacher": cfg.steps_per_teacher, "iterations": cfg.iterations,
                 "dropout_steps": cfg.dropout_steps, "dropout_interval": cfg.dropout_interval,
                 "dagger_rounds": cfg.dagger_rounds, "dagger_steps": cfg.dagger_steps,
                 "dagger_iterations": cfg.dagger_iterations, "h_coef": cfg.h_coef, "m_coef": cfg.m_coef,
                 "student_algo": algo, "student_model": dict(cfg.student_model)})
    return {"out": str(out), **metrics}


def compare_per_size(student_path: str, teachers: dict[int, str], episodes: int = 50, seed: int = 4242) -> list[dict]:
    """Evaluate the student and each teacher on the teacher's own swarm size (same episodes)."""
    from training.evaluate import evaluate

    student = load_policy(student_path)
    rows = []
    for n, path in sorted(teachers.items()):
        teacher = load_policy(path, fleet=student.n_max)
        env_cfg = EnvConfig(**teacher.env_config).for_swarm(n)
        t = evaluate(teacher.model, env_cfg, teacher.action_scale, episodes, agents=n, seed=seed)
        s = evaluate(student.model, env_cfg, student.action_scale, episodes, agents=n, seed=seed)
        keep = s["success_rate"] / t["success_rate"] if t["success_rate"] > 0 else math.nan
        rows.append({"n": n, "teacher_success": t["success_rate"], "student_success": s["success_rate"],
                     "kept": keep, "teacher_collisions": t["collisions"], "student_collisions": s["collisions"],
                     "teacher_hd": t["final_hd"], "student_hd": s["final_hd"]})
    return rows
