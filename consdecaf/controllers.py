"""The classical formation controller: no learning, the baseline of every comparison.

Each drone, every control period, from what it alone knows (its own state, the neighbours it
sees within ``delta_obs`` and their messages):

1. **map flooding** — its message is the swarm map of ``relay_map`` (every drone's last known
   position by id, flooded hop by hop), exactly what a ``relay_map`` policy sends; the swarm size
   ``n`` is the number of ids on its map;
2. **matching** — its own point is its partner in the min-sum matching of every drone on its map
   (at the positions the map holds, its own row as it sent it a period ago) to the points of
   ``formation(n)`` placed at the destination (``map_point``), solved by every drone for itself.
   Drones whose maps agree solve the same problem and pick distinct points without a word, also
   when the formation is wider than ``delta_obs``. (Until 2026-12 the matching took only the drone
   itself and its visible neighbours — ``matched_point``, the ``match_hint`` of the learned
   policies. Drones that see different subsets then solve different problems: at n = 16, whose
   ring is 5.2 m across against delta_obs 3 m, two drones could settle on one point, the guard
   holding them 0.4 m apart and a slot empty, in 4 of 50 episodes; docs/classical.md.) A drone
   that hears nobody keeps its map instead of ageing it (``_relayed``);
3. **PD** — ``a = -kp (p - point) - kd v`` (m/s², ENU), clipped per axis to the scenario's limit
   by the ``Policy`` wrapper; the separation guard (``consdecaf.safety``) goes after it when the
   caller sets one (``--guard``), as for any policy.

The gains: the simulator's PX4-style cascade answers an acceleration command with a first-order
lag of about 0.15 s (``EnvConfig.accel_lag``). With that lag the loop is ``tau s^3 + s^2 + kd s +
kp``; ``kp = 1.5``, ``kd = 2`` give damping 0.82 without the lag (1.2 % linear overshoot) and
stay well damped with it (stable for ``kd > tau kp``, here 2 > 0.23). ``scripts/classical_gains.py``
sweeps the gains in ``FormationEnv`` with and without the lag and measures overshoot, success
and contacts (docs/classical.md); these gains form without overshoot past the 0.15 m tolerance.

It is a ``FormationModel`` without weights, so ``consdecaf.policy.Policy`` wraps it unchanged:
the same ``step`` (flight, one drone), the same batched forward (``training.evaluate``), the same
message (the map) through the bridge's link. ``load_policy("classical")`` builds it;
``"classical:kp=2,kd=2.5,delta_obs=2,n_max=12,env=PATH"`` sets gains, range, agent slots, or
takes the whole scenario (``env_config``) of the policy file at ``PATH``.
"""

from __future__ import annotations

import torch

from consdecaf.models.base import FormationModel, ModelConfig
from consdecaf.observation import Observation

NAME = "classical"
KP, KD = 1.5, 2.0  #: PD gains, (m/s²)/m and (m/s²)/(m/s); see the module docstring
N_MAX = 16  #: agent slots by default: swarms of 2..16 drones (the map sends 3 numbers per slot); ``fleet`` raises it

#: the scenario ``consdecaf eval classical`` flies by default: the bundled student's (accelerations
#: to 2 m/s² through the simulator's 0.15 s lag, 200-step episodes, delta_obs 3 m), 5..8 drones;
#: fields not named keep ``training.env.EnvConfig``'s defaults (Table I)
DEFAULT_ENV = {"n_max": N_MAX, "agents": [5, 8], "dt": 0.1, "accel_limit": 2.0, "speed_limit": 2.0,
               "drag": 0.0, "accel_lag": 0.15, "episode_length": 200, "spawn_half_width": 2.0,
               "destination": [0.0, 10.0], "spacing": 1.0, "delta_obs": 3.0, "delta_safe": 0.3,
               "metric": "hd", "formed_tol": 0.15, "arrive_tol": 0.5}


class ClassicalController(FormationModel):
    """Flooded map + per-drone min-sum matching + PD (module docstring); no parameters.

    ``forward(obs, agent_index)`` returns ``(acceleration (B, A, 2), map message (B, A, 3 n_max),
    None, None)`` like every ``FormationModel``; ``agent_index (B, A)`` is each drone's id on the
    map (its slot in a batch of whole swarms, its own id in flight)."""

    relay_only = True  # its messages are the relayed map alone
    #: ``consdecaf.ablation`` switches that change it: the point it steers to IS the match, so
    #: there is no hint input to zero; the map can be replaced by the local count
    ablation_inputs = ("relay",)

    def __init__(self, n_max: int = N_MAX, kp: float = KP, kd: float = KD, spacing: float = 1.0,
                 shape: str = "default"):
        super().__init__(n_max, ModelConfig(relay_map=True, match_hint=True, map_hint=True, slot_spacing=spacing,
                                            slot_shape=shape))
        for name, value in (("kp", kp), ("kd", kd)):
            if not (isinstance(value, (int, float)) and value > 0):
                raise ValueError(f"{name} must be a positive gain, got {value!r}")
        self.kp, self.kd = float(kp), float(kd)

    def _relayed(self, obs: Observation, agent_index: torch.Tensor | None = None):
        """``relay_map``'s update, except that a drone which hears nobody keeps its map as it sent it
        (its own row refreshed) instead of ageing it: alone, it can learn nothing, and a map aged to
        its own row alone would send it to the formation of one drone, the destination, while
        the others form the rest (at 64 drones a drone on its way out to the 10 m ring lost every
        neighbour for 6 s and did so in 3 of 10 episodes). Ageing resumes as soon as it hears
        someone, so every copy is again older than its source and a dropped drone still leaves
        every map, at most ``n_max`` periods after the last isolated drone rejoins."""
        rank, size, channels = super()._relayed(obs, agent_index)
        if obs.own_message is None or obs.own_message.shape[-1] < channels.shape[-1] or "relay" in self.ablations:
            return rank, size, channels
        alone = ~obs.visible.any(-1) & obs.active
        if not bool(alone.any()):
            return rank, size, channels
        B, A = alone.shape
        if agent_index is None:
            agent_index = torch.arange(A, device=obs.own.device).expand(B, A)
        kept = obs.own_message[..., -channels.shape[-1]:].reshape(B, A, self.n_max, 3)
        fresh = channels.reshape(B, A, self.n_max, 3)
        mine = torch.nn.functional.one_hot(agent_index.long().clamp(0, self.n_max - 1), self.n_max).bool()
        kept = torch.where(mine.unsqueeze(-1), fresh, kept)
        table = torch.where(alone[..., None, None], kept, fresh)
        size = torch.where(alone, (table[..., 2] > 0).sum(-1).clamp(1, self.n_max), size)
        return rank, size, table.flatten(-2)

    def forward(self, obs: Observation, agent_index: torch.Tensor | None = None):
        point = self.own_point(obs, agent_index)          # relative to the destination, as obs.own
        accel = -self.kp * (obs.own[..., :2] - point) - self.kd * obs.own[..., 2:4]
        message = accel.new_zeros(*accel.shape[:2], 0)    # ``finish`` appends the map
        return self.finish(obs, accel, message, None, None)


def map_point(table: torch.Tensor, agent_index: torch.Tensor, points: torch.Tensor, valid: torch.Tensor
              ) -> torch.Tensor:
    """``(B, A, 2)``: each drone's partner in the min-sum matching of every drone on its map
    ``table (B, A, n_max, 3)`` (rows ``(x, y, freshness)`` by id, relative to the destination;
    ``relay_map``) to ``points (B, A, P, 2)`` (the formation at the destination, ``valid (B, A, P)``
    marking its points); its own row is ``agent_index (B, A)``. Solved by every drone for itself
    (``consdecaf.metrics.min_sum_assignment``); a drone left without a point (more drones on its
    map than the formation has points) takes its nearest."""
    from consdecaf.metrics import _pairwise, min_sum_assignment

    known = table[..., 2] > 0
    cost = _pairwise(table[..., :2], points)  # (B, A, n_max, P)
    own = agent_index.long().unsqueeze(-1)
    mine = torch.gather(min_sum_assignment(cost, known, valid), -1, own).squeeze(-1)
    own_cost = torch.gather(cost, -2, own.unsqueeze(-1).expand(*own.shape, cost.shape[-1])).squeeze(-2)
    nearest = own_cost.masked_fill(~valid, float("inf")).argmin(-1)
    pick = torch.where(mine >= 0, mine, nearest)
    return torch.gather(points, -2, pick[..., None, None].expand(*pick.shape, 1, 2)).squeeze(-2)


def is_classical(spec) -> bool:
    """Whether ``spec`` (a ``--policy`` / ``CKPT`` argument) names the classical controller."""
    return str(spec).split(":", 1)[0] == NAME


def parse_options(spec: str) -> dict:
    """``"classical:kp=2,delta_obs=2"`` → ``{"kp": 2.0, "delta_obs": 2.0}``; ``PolicyError`` naming
    the bad option otherwise."""
    from consdecaf.policy import PolicyError

    kinds = {"kp": float, "kd": float, "delta_obs": float, "n_max": int, "env": str}
    _, _, rest = str(spec).partition(":")
    out = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in kinds:
            raise PolicyError(f"{spec}: bad classical option {item!r}; use KEY=VALUE with KEY one of "
                              f"{', '.join(kinds)} (e.g. classical:kp=1.5,kd=2)")
        try:
            out[key] = kinds[key](value.strip())
        except ValueError:
            raise PolicyError(f"{spec}: option {key} needs a {kinds[key].__name__}, got {value.strip()!r}") from None
    return out


def classical_policy(spec: str = NAME, env_config: dict | None = None, shape: str | None = None,
                     fleet: int | None = None):
    """The classical controller behind the ``consdecaf.policy.Policy`` interface (``load_policy``),
    in the scenario ``env_config`` when given (an experiment's), else ``DEFAULT_ENV`` or ``env=``'s;
    ``shape`` replaces the scenario's formation shape; ``fleet`` (a swarm size) raises its agent
    slots to at least that many unless ``n_max=`` is given. It flies any swarm of 2 to ``n_max``."""
    from consdecaf.policy import Policy, PolicyError, read_policy_file

    options = parse_options(spec)
    env = dict(DEFAULT_ENV if env_config is None else env_config)
    if "env" in options:
        env = dict(read_policy_file(options.pop("env"))["env_config"])
    if fleet is not None and "n_max" not in options:
        env["n_max"] = max(int(env["n_max"]), int(fleet))
    for key in ("delta_obs", "n_max"):
        if key in options:
            env[key] = options.pop(key)
    if shape is not None:
        env["shape"] = shape
    if env["n_max"] < 2:
        raise PolicyError(f"{spec}: n_max must be >= 2, got {env['n_max']}")
    if not env["delta_obs"] > 0:
        raise PolicyError(f"{spec}: delta_obs must be a positive distance (m), got {env['delta_obs']}")
    lo, hi = env.get("agents", (2, env["n_max"]))
    env["agents"] = [min(lo, env["n_max"]), min(hi, env["n_max"])]
    try:
        model = ClassicalController(int(env["n_max"]), spacing=float(env.get("spacing", 1.0)),
                                    shape=env.get("shape", "default"), **options)
    except ValueError as exc:
        raise PolicyError(f"{spec}: {exc}") from None
    return Policy(model.eval(), NAME, env, action_scale=1.0, fleet_range=(2, model.n_max),
                  provenance={"controller": "classical", "spec": str(spec), "kp": model.kp, "kd": model.kd})
