"""``FormationEnv``: the batched formation scenario of the paper, as one tensor program.

``num_envs`` episodes step together; each has ``n_max`` agent slots of which ``n`` are active.
Dynamics are a double integrator per agent with control period ``dt``:

    a = clip(u, -accel_limit, accel_limit)            (per axis, paper Table I)
    v(t+1) = (1 - drag * dt) v(t) + a dt,  |v| <= speed_limit
    p(t+1) = p(t) + v(t+1) dt

Reward (shared by the swarm), with P the centroid-relative positions and Δ_f^n the target shape:

    r_f(t) = -d(P(t), Δ_f^n) - ω1 r_f(t-1)           eq. (1), d = Hausdorff ("hd") or PTP ("ptp")
    r_v(t) = -|p̄(t) - Δ_p| - ω2 r_v(t-1)             eq. (2)
    r_c(t) = Σ_{i≠j} [d(p_i, p_j) < δ_safe]           eq. (3), ordered pairs of active agents
    r(t)   = ω_f r_f + ω_v r_v - ω_c r_c               eq. (4)

Choices the paper leaves open, each a field of ``EnvConfig``: ``dt`` 0.1 s, ``delta_safe`` 0.3 m
(a Crazyflie-class quad is ~0.1 m across; formation slots are 1 m apart), episode length 100 steps.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch

from consdecaf.formations import formation_table
from consdecaf.metrics import hausdorff, nearest_distances, ptp_distances
from consdecaf.observation import Observation, build_observation


@dataclass
class EnvConfig:
    """The formation scenario; defaults follow the paper's Table I where it gives a value."""

    n_max: int = 8
    """agent slots per episode (N_max)"""
    agents: tuple[int, int] = (5, 8)
    """active agents per episode, drawn uniformly from [lo, hi]"""
    dt: float = 0.1
    """control period (s)"""
    accel_limit: float = 0.5
    """per-axis acceleration clip (m/s²), Table I: [-0.5, 0.5]"""
    speed_limit: float = 2.0
    """speed clip (m/s)"""
    drag: float = 0.0
    """linear velocity damping (1/s)"""
    accel_lag: float = 0.0
    """time constant (s) of a first-order lag between commanded and applied acceleration; 0 =
    none (the paper's double integrator). A PX4-style cascade in sitl_sim responds with about
    0.15 s"""
    episode_length: int = 100
    """steps per episode"""
    spawn_half_width: float = 2.0
    """initial positions uniform in [-w, w]² (m), Table I"""
    destination: tuple[float, float] = (0.0, 10.0)
    """Δ_p (m), Table I"""
    spacing: float = 1.0
    """formation slot spacing (m)"""
    shape: str = "default"
    """formation shape (``consdecaf.formations.SHAPES``): "default" (5-8 named, a ring
    otherwise), "ring"/"circle", "grid", "wedge", "line"; docs/formations.md"""
    delta_obs: float = 3.0
    """observation and communication range (m)"""
    delta_safe: float = 0.3
    """collision distance (m), eq. (3)"""
    omega_1: float = 0.9
    """formation lag ω1, eq. (1)"""
    omega_2: float = 0.7
    """navigation lag ω2, eq. (2)"""
    omega_f: float = 10.0
    """formation weight ω_f, eq. (4)"""
    omega_v: float = 5.0
    """navigation weight ω_v, eq. (4)"""
    omega_c: float = 6.0
    """collision weight ω_c, eq. (4)"""
    metric: str = "hd"
    """formation metric: "hd" (Hausdorff) or "ptp" (point-to-point)"""
    formed_tol: float = 0.15
    """formation counts as formed when its metric is under this (m)"""
    arrive_tol: float = 0.5
    """centroid within this of the destination counts as arrived (m)"""
    local_reward: float = 0.0
    """ω_l: each agent's reward also gets -ω_l x its distance to the nearest formation point (its
    part of the directed HD; under PTP: to its own slot); 0 = the paper's shared reward only.
    Not in the paper: per-agent credit, see docs/training.md"""
    local_collision: float = 0.0
    """ω_lc: each agent's reward also gets -ω_lc x its own contacts (neighbours closer than
    delta_safe) this step; 0 = collisions only in the shared reward (eq. 4). Not in the paper:
    per-agent credit for separation, see docs/training.md"""
    proximity_radius: float = 0.0
    """r_p (m): with local_collision, a neighbour at distance d counts clamp((r_p - d) / (r_p -
    delta_safe), 0, 1) instead of 1 if d < delta_safe, so the charge ramps up while drones
    close in; 0 = contacts only. Must lie between delta_safe and delta_obs"""
    spawn_dropout: float = 0.0
    """fraction of episodes that start in the state right after a drop-out: the formation of n +
    1 agents with one random agent removed (n the episode's agent count; n + 1 <= n_max),
    centred at a random point between the spawn square and the destination, jittered by up to
    0.05 m; the rest spawn uniformly (Table I). Training only: evaluations always use the
    uniform spawn. Not in the paper, see docs/training.md"""
    dropout_interval: int = 0
    """deactivate a random active agent every this many steps (0 = off)"""
    dropout_floor: int = 5
    """never drop below this many active agents"""

    def __post_init__(self):
        if isinstance(self.agents, int):
            self.agents = (self.agents, self.agents)
        self.agents = tuple(int(a) for a in self.agents)
        self.destination = tuple(float(d) for d in self.destination)
        lo, hi = self.agents
        if not 2 <= lo <= hi:
            raise ValueError(f"agents must be n >= 2 or a range lo <= hi with lo >= 2, got {self.agents}")
        if hi > self.n_max:
            raise ValueError(f"agents={hi} is more than n_max={self.n_max}")
        for name in ("local_reward", "local_collision"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        for name in ("dt", "accel_limit", "speed_limit", "spacing", "delta_obs", "delta_safe",
                     "formed_tol", "arrive_tol", "spawn_half_width"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        from consdecaf.formations import check_shape

        check_shape(self.shape)
        if self.metric not in ("hd", "ptp"):
            raise ValueError(f"metric must be 'hd' or 'ptp', got {self.metric!r}")
        if self.episode_length < 1 or self.dropout_interval < 0 or self.drag < 0:
            raise ValueError("episode_length must be >= 1, dropout_interval and drag >= 0")
        if not (math.isfinite(self.accel_lag) and self.accel_lag >= 0):
            raise ValueError(f"accel_lag must be a time constant >= 0 (s), got {self.accel_lag!r}")
        if self.delta_safe >= self.delta_obs:
            raise ValueError(f"delta_safe ({self.delta_safe}) must be smaller than delta_obs ({self.delta_obs})")
        r_p = self.proximity_radius
        if not (isinstance(r_p, (int, float)) and math.isfinite(r_p)) or (
                r_p != 0 and not self.delta_safe < r_p <= self.delta_obs):
            raise ValueError(f"proximity_radius must be 0 (off) or between delta_safe ({self.delta_safe}) "
                             f"and delta_obs ({self.delta_obs}) m, got {r_p!r}")
        if r_p and not self.local_collision:
            raise ValueError(f"proximity_radius {r_p} shapes the local_collision charge, which is 0 (off); "
                             "set local_collision > 0 or leave proximity_radius at 0")
        if not (isinstance(self.spawn_dropout, (int, float)) and 0.0 <= self.spawn_dropout <= 1.0):
            raise ValueError(f"spawn_dropout must be a fraction in [0, 1], got {self.spawn_dropout!r}")
        if not 2 <= self.dropout_floor:
            raise ValueError(f"dropout_floor must be >= 2, got {self.dropout_floor}")

    def for_swarm(self, n: int) -> "EnvConfig":
        """This scenario for swarms of exactly ``n`` drones (``n_max`` raised to ``n`` if needed).

        Up to ``SCALE_FROM`` (8) drones nothing else changes. A larger swarm needs more room and
        more time, by one rule (docs/formations.md): the spawn square grows so that it holds as many
        drones per square metre as 8 in the Table I square, ``spawn_half_width x sqrt(n / 8)``, and
        the episode grows by twice the time to fly, at ``speed_limit``, the extra distance from the
        farthest spawn corner to the farthest slot: the growth of the spawn's half-diagonal plus
        the growth of the formation's radius over the same shape's at 8 drones (twice: to
        accelerate, brake and go round one another)."""
        half, extra_s = swarm_scale(self, n)
        return EnvConfig(**{**asdict(self), "agents": (n, n), "n_max": max(self.n_max, n),
                            "spawn_half_width": half,
                            "episode_length": self.episode_length + math.ceil(extra_s / self.dt - 1e-9)})


SCALE_FROM = 8  #: the largest swarm of the Table I scenario; ``EnvConfig.for_swarm`` scales beyond it


def swarm_scale(config: EnvConfig, n: int) -> tuple[float, float]:
    """``(spawn_half_width (m), extra seconds)`` for ``n`` drones in the scenario ``config``: the
    rule of ``EnvConfig.for_swarm``, for callers that place their own drones (``consdecaf fly``)."""
    from consdecaf.formations import formation_radius

    if n <= SCALE_FROM:
        return float(config.spawn_half_width), 0.0
    half = config.spawn_half_width * math.sqrt(n / SCALE_FROM)
    farther = (half - config.spawn_half_width) * math.sqrt(2.0) + max(
        0.0, formation_radius(n, config.spacing, config.shape)
        - formation_radius(SCALE_FROM, config.spacing, config.shape))
    return half, 2.0 * farther / config.speed_limit


@dataclass
class EnvState:
    """Everything that evolves, ``(B, N, ...)`` per agent or ``(B,)`` per episode."""

    pos: torch.Tensor
    vel: torch.Tensor
    acc: torch.Tensor  #: applied acceleration (differs from the command under ``accel_lag``)
    active: torch.Tensor
    t: torch.Tensor
    r_f: torch.Tensor  #: previous formation reward term (eq. 1 lag)
    r_v: torch.Tensor  #: previous navigation reward term (eq. 2 lag)
    travelled: torch.Tensor
    formed_at: torch.Tensor  #: first step at which the shape was formed, -1 until then
    extras: dict = field(default_factory=dict)


class FormationEnv:
    """Batched formation environment. ``step(actions)`` advances every episode by one ``dt``.

    ``reset()`` and ``step()`` return an ``Observation`` (see ``consdecaf.observation``);
    ``step`` also returns the shared reward ``(B,)``, ``done (B,)`` and an info dict of per-step
    metrics (``metric``, ``hd``, ``formed``, ``collisions``, ``distance_to_destination``, ...).
    Finished episodes reset automatically; ``info["final"]`` then holds their last metrics.
    """

    def __init__(self, config: EnvConfig | None = None, num_envs: int = 64, seed: int | None = None,
                 device: str | torch.device = "cpu", compile: bool = False, **overrides):
        self.config = config = EnvConfig(**{**(asdict(config) if config else {}), **overrides})
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs, self.device = num_envs, torch.device(device)
        self.n_max = config.n_max
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed if seed is not None else torch.seed())
        self.destination = torch.tensor(config.destination, device=self.device)
        self.targets, self.target_valid = formation_table(config.n_max, config.spacing, device=self.device,
                                                              shape=config.shape)
        self._arange = torch.arange(config.n_max, device=self.device)
        # torch.compile fuses the step into a few C++ kernels (needs a C++ compiler; the first
        # step of each batch size compiles for ~20 s). Off by default; the benchmark measures both.
        self._transition = (torch.compile(self._transition_eager, dynamic=False) if compile
                            else self._transition_eager)
        self.state: EnvState | None = None
        self.obs: Observation | None = None

    # ------------------------------------------------------------------ reset
    def _initial(self, count: int, n_agents: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        c, g, dev = self.config, self.generator, self.device
        lo, hi = c.agents
        if n_agents is None:
            n_agents = torch.randint(lo, hi + 1, (count,), generator=g, device=dev)
        active = self._arange.unsqueeze(0) < n_agents.unsqueeze(1)
        pos = (torch.rand(count, c.n_max, 2, generator=g, device=dev) * 2 - 1) * c.spawn_half_width
        if c.spawn_dropout > 0:
            pos, active = self._spawn_after_dropout(pos, active, n_agents)
        pos = pos * active.unsqueeze(-1)
        zeros = torch.zeros(count, device=dev)
        return dict(pos=pos, vel=torch.zeros_like(pos), acc=torch.zeros_like(pos), active=active,
                    t=torch.zeros(count, dtype=torch.long, device=dev), r_f=zeros, r_v=zeros.clone(),
                    travelled=torch.zeros(count, c.n_max, device=dev),
                    formed_at=torch.full((count,), -1, dtype=torch.long, device=dev))

    def _spawn_after_dropout(self, pos, active, n_agents):
        """``spawn_dropout``: replace a random share of the uniform spawns by the (n+1)-formation
        minus one random agent, the state a swarm is in right after a drop-out."""
        c, g, dev = self.config, self.generator, self.device
        count = len(n_agents)
        pick = (torch.rand(count, generator=g, device=dev) < c.spawn_dropout) & (n_agents < c.n_max)
        idx = pick.nonzero().squeeze(-1)
        if len(idx) == 0:
            return pos, active
        bigger = n_agents[idx] + 1
        shape = self.targets[bigger]  # (m, n_max, 2), slots >= bigger are zero
        removed = (torch.rand(len(idx), generator=g, device=dev) * bigger).long().clamp(max=c.n_max - 1)
        keep = (self._arange < bigger.unsqueeze(1)) & (self._arange != removed.unsqueeze(1))
        centre = ((torch.rand(len(idx), 2, generator=g, device=dev) * 2 - 1) * c.spawn_half_width
                  + torch.rand(len(idx), 1, generator=g, device=dev) * self.destination)
        jitter = (torch.rand(len(idx), c.n_max, 2, generator=g, device=dev) * 2 - 1) * 0.05
        pos, active = pos.clone(), active.clone()
        pos[idx] = shape + centre.unsqueeze(1) + jitter
        active[idx] = keep
        return pos, active

    def reset(self, n_agents: int | torch.Tensor | None = None, positions: torch.Tensor | None = None
              ) -> Observation:
        """Start every episode afresh; optionally fix the number of agents or the start positions."""
        if isinstance(n_agents, int):
            if not 2 <= n_agents <= self.n_max:
                raise ValueError(f"n_agents must be in [2, n_max={self.n_max}], got {n_agents}")
            n_agents = torch.full((self.num_envs,), n_agents, device=self.device)
        init = self._initial(self.num_envs, n_agents)
        if positions is not None:
            init["pos"] = positions.to(self.device, torch.float32) * init["active"].unsqueeze(-1)
        self.state = EnvState(**init)
        self.obs = self._observe()
        return self.obs

    # ------------------------------------------------------------------ step
    def step(self, actions: torch.Tensor, messages: torch.Tensor | None = None):
        """Advance one control period. ``actions (B, N, 2)`` accelerations; ``messages (B, N, M)``
        the messages agents send for the next step (placed in the next observation)."""
        c, s = self.config, self.state
        if s is None:
            raise RuntimeError("call reset() before step()")
        if actions.shape != s.pos.shape:
            raise ValueError(f"actions must have shape {tuple(s.pos.shape)}, got {tuple(actions.shape)}")
        if not torch.isfinite(actions).all():
            raise ValueError("actions contain NaN or inf")
        drop_score = None
        if c.dropout_interval:
            drop_score = torch.rand(s.active.shape, generator=self.generator, device=self.device)
        (s.pos, s.vel, s.acc, s.active, s.t, s.r_f, s.r_v, s.travelled, s.formed_at, obs, reward, info) = \
            self._transition(s.pos, s.vel, s.acc, s.active, s.t, s.r_f, s.r_v, s.travelled, s.formed_at,
                             actions, messages, drop_score)
        done = s.t >= c.episode_length
        if bool(done.any()):
            info["final"] = {k: v.clone() for k, v in info.items() if isinstance(v, torch.Tensor)}
            info["final"]["success"] = info["formed"] & (info["distance_to_destination"] < c.arrive_tol)
            self._reset_where(done)
            if messages is not None:
                messages = messages * (~done).view(-1, 1, 1).to(messages.dtype)
            obs = self._observe(messages)
        self.obs = obs
        return obs, reward, done, info

    def _transition_eager(self, pos, vel, acc, active, t, r_f, r_v, travelled, formed_at, actions,
                          messages, drop_score):
        """One step of every episode as a pure function of tensors (compiled when ``compile``)."""
        c = self.config
        act = active.unsqueeze(-1).to(pos.dtype)
        accel = actions.clamp(-c.accel_limit, c.accel_limit) * act
        if c.accel_lag > 0:  # first-order lag, exact over one step: a ← a + (1 - e^(-dt/τ)) (u - a)
            accel = acc + (1.0 - math.exp(-c.dt / c.accel_lag)) * (accel - acc)
        new_vel = vel * (1.0 - c.drag * c.dt) + accel * c.dt
        speed = new_vel.norm(dim=-1, keepdim=True)
        new_vel = new_vel * (c.speed_limit / speed.clamp(min=c.speed_limit))
        new_pos = pos + new_vel * c.dt
        travelled = travelled + (new_pos - pos).norm(dim=-1)
        t = t + 1
        if drop_score is not None:  # dropout schedule: one random active agent every interval
            due = (t % c.dropout_interval == 0) & (active.sum(-1) > c.dropout_floor)
            victim = drop_score.masked_fill(~active, -1.0).argmax(-1)
            drop = due.unsqueeze(-1) & (self._arange.unsqueeze(0) == victim.unsqueeze(-1))
            active = active & ~drop
            keep = (~drop).unsqueeze(-1).to(pos.dtype)
            new_pos, new_vel, accel = new_pos * keep, new_vel * keep, accel * keep
        obs = build_observation(new_pos, new_vel, active, self.destination, c.delta_obs, self.n_max,
                                messages=messages)
        metric, hd, centroid_dist, collisions, nearest, charge = self._metrics(new_pos, active, obs)
        r_f = -metric - c.omega_1 * r_f  # eq. (1)
        r_v = -centroid_dist - c.omega_2 * r_v  # eq. (2)
        reward = c.omega_f * r_f + c.omega_v * r_v - c.omega_c * collisions  # eq. (4)
        formed = metric < c.formed_tol
        formed_at = torch.where(formed & (formed_at < 0), t, formed_at)
        n_active = active.sum(-1)
        info = {"metric": metric, "hd": hd, "formed": formed, "collisions": collisions,
                "distance_to_destination": centroid_dist, "n_active": n_active,
                "travelled": travelled.sum(-1) / n_active, "formed_at": formed_at,
                "r_f": r_f, "r_v": r_v}
        if self.per_agent_reward:  # per-agent rewards (B, N): the shared one plus the own terms
            own = reward.unsqueeze(-1)
            if c.local_collision:
                own = own - c.local_collision * charge
            if c.local_reward:
                own = own - c.local_reward * nearest
            info["agent_reward"] = own * active.to(pos.dtype)
        return new_pos, new_vel, accel, active, t, r_f, r_v, travelled, formed_at, obs, reward, info

    def deactivate(self, drop: torch.Tensor, messages: torch.Tensor | None = None) -> Observation:
        """Remove the agents marked in ``drop (B, N)`` bool now (a drop-out chosen by the caller);
        returns the observation rebuilt with ``messages`` (the last ones sent)."""
        s = self.state
        s.active = s.active & ~drop.to(self.device)
        keep = s.active.unsqueeze(-1).to(s.pos.dtype)
        s.pos, s.vel, s.acc = s.pos * keep, s.vel * keep, s.acc * keep
        self.obs = self._observe(messages)
        return self.obs

    def _reset_where(self, done: torch.Tensor) -> None:
        idx = done.nonzero().squeeze(-1)
        fresh = self._initial(len(idx))
        for name, value in fresh.items():
            getattr(self.state, name)[idx] = value

    # ------------------------------------------------------------------ metrics
    def formation_metrics(self, obs: Observation | None = None):
        """``(metric, hd, centroid distance to destination, collisions)`` now, each ``(B,)``."""
        s = self.state
        return self._metrics(s.pos, s.active, self._observe() if obs is None else obs)[:4]

    @property
    def per_agent_reward(self) -> bool:
        """``step`` also returns per-agent rewards in ``info["agent_reward"]`` (``local_reward`` or
        ``local_collision`` > 0)."""
        return bool(self.config.local_reward or self.config.local_collision)

    def _metrics(self, pos, active, obs: Observation):
        # Collisions come from the observation's neighbour distances: delta_safe < delta_obs, so
        # every pair closer than delta_safe is a visible pair (counted once per direction, eq. 3).
        c = self.config
        actf = active.unsqueeze(-1).to(pos.dtype)
        n_active = active.sum(-1)
        centroid = (pos * actf).sum(1) / n_active.unsqueeze(-1)
        rel = (pos - centroid.unsqueeze(1)) * actf
        targets, valid = self.targets[n_active], self.target_valid[n_active]
        hd = hausdorff(rel, targets, active, valid)
        own = None   # each active agent's part of the metric (the local reward)
        if c.metric == "hd":
            metric = hd
        else:  # PTP: active agents in slot order fly to the slots of the same rank
            rank = (active.long().cumsum(-1) - 1).clamp(min=0)
            own = ptp_distances(rel, targets, rank, active)
            metric = own.max(dim=-1).values
        centroid_dist = (centroid - self.destination).norm(dim=-1)
        contacts = ((obs.distance < c.delta_safe) & obs.visible).sum(-1).to(pos.dtype)  # (B, N) per agent
        collisions = contacts.sum(-1)
        charge = contacts  # what local_collision charges each agent: its contacts, or with r_p a ramp
        if c.proximity_radius:  # validated: only together with local_collision
            ramp = ((c.proximity_radius - obs.distance) / (c.proximity_radius - c.delta_safe)).clamp(0.0, 1.0)
            charge = (ramp * obs.visible.to(pos.dtype)).sum(-1)
        # the local reward: under HD each active agent's distance to its nearest formation point,
        # under PTP to its own slot
        nearest = None
        if c.local_reward:
            nearest = own if own is not None else nearest_distances(rel, targets, active, valid)
        return metric, hd, centroid_dist, collisions, nearest, charge

    def _observe(self, messages: torch.Tensor | None = None) -> Observation:
        s = self.state
        return build_observation(s.pos, s.vel, s.active, self.destination, self.config.delta_obs,
                                 self.n_max, messages=messages)

    def global_state(self) -> torch.Tensor:
        """Critic input ``(B, 5N + 3)``: positions relative to the destination, velocities and
        activity of every slot, elapsed fraction of the episode and the two lagged reward terms."""
        c, s = self.config, self.state
        act = s.active.to(s.pos.dtype)
        rel = (s.pos - self.destination) * act.unsqueeze(-1)
        return torch.cat([rel.flatten(1), s.vel.flatten(1), act, (s.t.float() / c.episode_length).unsqueeze(-1),
                          s.r_f.unsqueeze(-1), s.r_v.unsqueeze(-1)], dim=-1)

    @property
    def state_size(self) -> int:
        return 5 * self.n_max + 3
