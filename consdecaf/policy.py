"""Policy files: save, load (weights-only), and the inference helper flight uses.

A policy file is ONE ``torch.save`` of plain containers and tensors — loadable with
``torch.load(path, weights_only=True)`` — holding the weights, the full config that built them
(model and environment), and the metrics and command that produced them::

    {"format": "consdecaf-policy", "version": 2, "algo": "consmac", "n_max": 8,
     "model_config": {...}, "env_config": {...}, "action_scale": 2.0,
     "state_dict": {...}, "metrics": {...}, "provenance": {...}}

Version 2 dropped the config fields of ``RETIRED_FIELDS`` (switches no recipe used). A version-1
file still loads: ``read_policy_file`` removes those fields where they hold the value the code now
fixes, and refuses in one line a file whose field selects the removed behaviour.

Flight, one drone, one control period at a time (CPU, batch of one, no grad)::

    policy = load_policy("consdecaf/policies/consmac_n7_ce1.pt")
    policy.reset()                                   # own message := zeros
    accel, message = policy.step(p, v, nbr_p, nbr_v, nbr_messages, destination)
    # broadcast `message`; next period pass what the link delivered as nbr_messages

``step`` builds the observation with ``consdecaf.observation.local_observations`` (the same builder
as training) from the drone's own previous message, which the policy keeps, and returns the
acceleration command (m/s², ENU, clipped to the trained limit) and the message to send.
``step_many`` does the same for several drones at once (twins of one policy, ``Policy.twin``):
one batched forward, each row built from one drone's inputs alone.
"""

from __future__ import annotations

import copy
import os
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import torch

from consdecaf.models import ModelConfig, build_model
from consdecaf.observation import Observation, local_observations

FORMAT = "consdecaf-policy"
VERSION = 2
#: config fields retired in format 2, each with the one value its behaviour is now fixed to
#: (docs/config.md): ``hd_reduce`` "mean" (the average-Hausdorff reward), ``local_target``
#: "matched" (per-agent credit against a min-sum matching) and ``match_frame`` "centroid" (the
#: match hint in the centroid frame) were tried in results now archived; no recipe used them since
RETIRED_FIELDS = {
    "env_config": {"hd_reduce": "max", "local_target": "nearest"},
    "model_config": {"match_frame": "destination"},
}


class PolicyError(ValueError):
    """A file that is not a usable policy (one clear line)."""


def _plain(value):
    """Tuples → lists, recursively: what ``weights_only`` loading reads back without surprises."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def atomic_save(obj, path: str | os.PathLike) -> None:
    """``torch.save`` to a temporary file beside ``path``, then ``os.replace``: never half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def policy_dict(model, algo: str, env_config: dict, action_scale: float, metrics: dict | None = None,
                provenance: dict | None = None, half: bool = False) -> dict:
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu().clone()
             for k, v in model.state_dict().items()}
    return {"format": FORMAT, "version": VERSION, "algo": algo, "n_max": int(model.n_max),
            "model_config": _plain(asdict(model.config)), "env_config": _plain(env_config),
            "action_scale": float(action_scale), "state_dict": state,
            "metrics": _plain(metrics or {}), "provenance": _plain(provenance or {})}


def save_policy(path, model, algo: str, env_config: dict, action_scale: float, metrics=None,
                provenance=None, half: bool = False) -> None:
    """Write a policy file atomically (float16 weights with ``half=True``)."""
    atomic_save(policy_dict(model, algo, env_config, action_scale, metrics, provenance, half), path)


def read_policy_file(path) -> dict:
    """Load and validate the dict of a policy (or training checkpoint holding one)."""
    path = Path(path)
    if not path.is_file():
        raise PolicyError(f"{path}: no such policy file")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, corrupt, or not a torch file at all
        reason = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise PolicyError(f"{path}: not a readable policy file ({reason})") from None
    if isinstance(data, dict) and isinstance(data.get("policy"), dict):
        data = data["policy"]  # a training checkpoint: use the policy inside it
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise PolicyError(f"{path}: not a consdecaf policy file (train one with `consdecaf train`)")
    version = data.get("version")
    if version not in range(1, VERSION + 1):
        raise PolicyError(f"{path}: policy format version {version!r}, this code reads 1 to {VERSION}")
    return migrate(data, path)


def drop_retired(values: dict, retired: dict, where: str = "") -> dict:
    """``values`` without the ``retired`` fields (name → the value now fixed) that hold that value;
    ``ValueError`` (one line, naming ``where`` + the field) if one holds another: the behaviour it
    selects was removed."""
    out = dict(values)
    for name, fixed in retired.items():
        if name in out and out.pop(name) != fixed:
            raise ValueError(f"{where}{name} = {values[name]!r} selects a removed behaviour (only {fixed!r} "
                             f"remains, docs/config.md); a consdecaf from before policy format 2 has it")
    return out


def migrate(data: dict, path="policy") -> dict:
    """A policy dict of any readable version as the current version (``RETIRED_FIELDS``)."""
    out = dict(data)
    try:
        for key, retired in RETIRED_FIELDS.items():
            if isinstance(out.get(key), dict):
                out[key] = drop_retired(out[key], retired, f"{key}.")
    except ValueError as exc:
        raise PolicyError(f"{path}: {exc}") from None
    out["version"] = VERSION
    return out


def model_from_dict(data: dict, path="policy"):
    known = {f.name for f in fields(ModelConfig)}
    config = ModelConfig(**{k: v for k, v in data["model_config"].items() if k in known})
    model = build_model(data["algo"], int(data["n_max"]), config)
    state = {k: v.float() if v.is_floating_point() else v for k, v in data["state_dict"].items()}
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise PolicyError(f"{path}: weights do not match the {data['algo']} network ({str(exc).splitlines()[0][:100]})") from None
    return model.eval()


class Policy:
    """A trained formation policy for inference: deterministic (Gaussian mean) actions."""

    def __init__(self, model, algo: str, env_config: dict, action_scale: float, metrics=None, provenance=None,
                 fleet_range: tuple[int, int] | None = None):
        self.model, self.algo = model, algo
        self._fleet_range = fleet_range
        self.env_config, self.metrics, self.provenance = env_config, metrics or {}, provenance or {}
        self.n_max = model.n_max
        self.delta_obs = float(env_config.get("delta_obs", 3.0))
        self.accel_limit = float(env_config.get("accel_limit", 0.5))
        self.action_scale = float(action_scale)
        self.message_size = model.message_size
        self.message: torch.Tensor | None = None
        self.guard = None  # a consdecaf.safety.SeparationGuard applied to every action, or None
        self.reset()

    @property
    def fleet_range(self) -> tuple[int, int]:
        """``(fewest, most)`` drones the policy was trained for: its env config's ``agents`` (n, or
        [lo, hi] for a distilled student), else 1 to ``n_max``; a controller that was not trained
        (the classical one) says its own."""
        if self._fleet_range is not None:
            return self._fleet_range
        agents = self.env_config.get("agents")
        if isinstance(agents, (list, tuple)) and len(agents) == 2:
            return int(agents[0]), int(agents[1])
        if isinstance(agents, (int, float)):
            return int(agents), int(agents)
        return 1, self.n_max

    def reset(self) -> None:
        """Forget the own message (start of a flight, or after a drop-out)."""
        self.message = torch.zeros(self.message_size) if self.message_size else None

    @torch.no_grad()
    def forward(self, obs: Observation, agent_index=None):
        """Batched inference: ``(acceleration (B, A, 2) clipped, next_message or None, h, estimate)``."""
        mean, message, h, estimate = self.model(obs, agent_index)
        accel = (mean * self.action_scale).clamp(-self.accel_limit, self.accel_limit)
        if self.guard is not None:
            accel = self.guard(obs, accel, self.accel_limit)
        return accel, message, h, estimate

    @torch.no_grad()
    def act(self, obs: Observation, agent_index: int | None = None) -> tuple[np.ndarray, torch.Tensor | None]:
        """One drone: ``obs`` from ``local_observation`` (batch and agent size 1).
        Returns ``(acceleration (2,) m/s² numpy, message (M,) or None)`` and keeps the message."""
        index = None if agent_index is None else torch.tensor([[int(agent_index)]])
        accel, message, _, _ = self.forward(obs, index)
        self.message = None if message is None else message[0, 0].clone()
        return accel[0, 0].numpy().astype(np.float64), self.message

    def step(self, own_position, own_velocity, neighbour_positions, neighbour_velocities,
             neighbour_messages, destination, agent_index: int | None = None):
        """Build the local observation (with the kept own message) and act; see the module docstring."""
        return step_many([self], [own_position], [own_velocity], [neighbour_positions], [neighbour_velocities],
                         [neighbour_messages], destination, [agent_index])[0]

    def twin(self) -> "Policy":
        """Another drone's copy: the same network (and guard), its own message. Twins decide
        together in one batched forward (``step_many``)."""
        other = copy.copy(self)
        other.reset()
        return other


def step_many(policies: list[Policy], own_positions, own_velocities, neighbour_positions, neighbour_velocities,
              neighbour_messages, destination, agent_indices=None) -> list[tuple[np.ndarray, torch.Tensor | None]]:
    """``Policy.step`` of several drones in one forward: drone ``b`` is ``policies[b]`` (twins,
    one network: ``Policy.twin``) with its own inputs, each a list over the drones as ``step``
    takes them; ``agent_indices[b]`` its slot or None. Row ``b`` of the batch is built from drone
    ``b``'s inputs and kept message alone (``local_observations``), so each decision is the one
    ``step`` would make; each policy keeps its new message. Returns ``[(acceleration, message)]``."""
    lead = policies[0]
    if any(p.model is not lead.model or p.guard is not lead.guard for p in policies):
        raise ValueError("step_many needs twins of one policy (Policy.twin): one network, one guard")
    use = lead.message is not None
    msgs = None
    if use:
        msgs = [m if m is not None or not len(nbr) else torch.zeros(len(nbr), lead.message_size)  # nothing received
                for m, nbr in zip(neighbour_messages, neighbour_positions)]
    obs = local_observations(own_positions, own_velocities, neighbour_positions, neighbour_velocities,
                             destination, lead.delta_obs, lead.n_max,
                             own_messages=[p.message for p in policies] if use else None,
                             neighbour_messages=msgs)
    index = None
    if agent_indices is not None and any(i is not None for i in agent_indices):
        # no slot reads as slot 0, as ``agent_index=None`` does for a batch of one drone
        index = torch.tensor([[0 if i is None else int(i)] for i in agent_indices])
    accel, message, _, _ = lead.forward(obs, index)
    accel = accel[:, 0].numpy().astype(np.float64)
    out = []
    for b, p in enumerate(policies):
        p.message = None if message is None else message[b, 0].clone()
        out.append((accel[b], p.message))
    return out


BUNDLED_DIR = Path(__file__).resolve().parent / "policies"
# The package ships only the policies its commands use, each with its model card beside it:
#   BUNDLED_NAME    `load_policy("bundled")` and `consdecaf fly`: the student distilled from four
#                   per-size MAPPO-relay teachers (messages relay a hand-computed rank and swarm
#                   size, not ConsMAC's learned messages), with a drop-out replay and three DAgger
#                   rounds; docs/results/distill_bundled_student/ (teachers in its policies/).
#   MAPPO_AF_NAME   the MAPPO-AF baseline student (no messages), `consdecaf experiment adaptive`.
#   consmac_n7_ce1.pt  the 30-minute ConsMAC policy (docs/results/training_30min_n7/).
# Every other policy lives beside its result in docs/results/ and is loaded by its path.
BUNDLED_NAME = "student_spawn_5to8.pt"
MAPPO_AF_NAME = "mappo_af_5to8.pt"   #: the MAPPO-AF baseline student (no messages), for Fig. 5


def bundled_policy_path(name: str = "bundled") -> Path:
    """Path of a policy shipped in ``consdecaf/policies/``: ``"bundled"`` is ``BUNDLED_NAME``, any
    other name a file in that folder. ``PolicyError`` naming the file if it is not there: the
    package never falls back to another policy."""
    path = BUNDLED_DIR / (BUNDLED_NAME if name == "bundled" else name)
    if not path.is_file():
        what = "the bundled policy" if name == "bundled" else "the shipped policy"
        raise PolicyError(f"{what} {path} is missing (a broken install?); reinstall the package "
                          f"or pass a policy file (--policy PATH)")
    return path


def load_policy(path, shape: str | None = None, fleet: int | None = None) -> Policy:
    """Load a policy (or the policy inside a training checkpoint); ``PolicyError`` if it is not one.
    ``"bundled"`` loads the policy shipped with the package (``bundled_policy_path``);
    ``"classical"`` (with options, ``"classical:kp=2"``) builds the classical controller
    (``consdecaf.controllers``), which has no file.

    ``shape`` (``consdecaf.formations.SHAPES``) flies another formation than the file's: the
    scenario's ``shape`` and the shape the model's slot or match hint points at. A learned policy
    keeps its weights, trained on its own shape (``"default"`` for every shipped file), so only a
    hint tells it about the new one. ``fleet``: the swarm size it will fly; the classical
    controller gets at least that many agent slots (its map holds one row per drone)."""
    from consdecaf.controllers import classical_policy, is_classical
    from consdecaf.formations import check_shape

    if shape is not None:
        try:
            check_shape(shape)
        except ValueError as exc:
            raise PolicyError(str(exc)) from None
    if is_classical(path):
        return classical_policy(str(path), shape=shape, fleet=fleet)
    if str(path) == "bundled":
        path = bundled_policy_path()
    data = read_policy_file(path)
    if shape is not None:
        data = {**data, "env_config": {**data["env_config"], "shape": shape},
                "model_config": {**data["model_config"], "slot_shape": shape}}
    try:
        model = model_from_dict(data, path)
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, PolicyError):
            raise
        raise PolicyError(f"{path}: incomplete policy file ({type(exc).__name__}: {exc})") from None
    return Policy(model, data["algo"], data["env_config"], data["action_scale"], data.get("metrics"),
                  data.get("provenance"))


def export_policy(src, dst, half: bool = True, metrics: dict | None = None, **provenance) -> dict:
    """Copy the policy in ``src`` (policy file or training checkpoint) to ``dst``, float16 weights
    by default, adding ``provenance`` entries (e.g. the command that trained it) and replacing the
    recorded metrics when ``metrics`` is given (e.g. a ``consdecaf eval --json`` result)."""
    data = read_policy_file(src)
    model = model_from_dict(data, src)
    out = policy_dict(model, data["algo"], data["env_config"], data["action_scale"], metrics or data.get("metrics"),
                      {**data.get("provenance", {}), **provenance}, half=half)
    atomic_save(out, dst)
    return out
