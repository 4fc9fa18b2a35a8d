"""``TrainConfig``: every setting of a training run, in one dataclass; the CLI is derived from it.

Settings come from, in rising priority: the defaults below, a TOML file (``--config FILE``; top-level
keys for the training fields, ``[env]`` and ``[model]`` tables for the nested configs) and
command-line flags (``--num-envs``, ``--delta-obs``, ``--hidden`` ...: every field of the three
dataclasses, flattened, one flag each). Each field's docstring, the string literal under it, is its
help text (``field_docs``).
"""

from __future__ import annotations

import argparse
import ast
import inspect
import textwrap
import tomllib
from dataclasses import MISSING, asdict, dataclass, field, fields

from consdecaf.models import MODELS, ModelConfig
from consdecaf.policy import RETIRED_FIELDS, drop_retired
from training.env import EnvConfig


class ConfigError(ValueError):
    """A bad config value or file (one clear line)."""


@dataclass
class TrainConfig:
    """A MAPPO training run. Defaults follow the paper's Table I where it gives a value."""

    algo: str = "consmac"
    """network (``consdecaf.models.MODELS``): consmac, consmac_no_ce, tarmac, tarmac_ce, masia,
    mappo or mappo_relay"""
    seed: int = 0
    """seed for torch and the environment"""
    num_envs: int = 64
    """parallel episodes per update (each update collects one episode per env)"""
    updates: int = 500
    """number of PPO updates (rollout + optimisation)"""
    time_budget_s: float = 0.0
    """stop after this many seconds of wall clock (0 = no limit)"""
    device: str = "cpu"
    """torch device"""
    threads: int = 1
    """torch CPU threads (the machine is shared: keep 1)"""
    out: str = "runs/train"
    """output directory (checkpoints, metrics.csv, TensorBoard events)"""
    init_from: str = ""
    """start from another run's weights (its checkpoint.pt: actor, critic, value norm, log-std; a
    policy file: the actor), with a fresh optimiser and update count, e.g. to fine-tune in a
    new scenario"""
    lr: float = 1e-4
    """Adam learning rate (paper: 1e-4)"""
    gamma: float = 0.8
    """discount (paper: 0.8)"""
    gae_lambda: float = 0.95
    """GAE lambda (paper: 0.95)"""
    clip: float = 0.2
    """PPO ratio clip epsilon (eq. 5)"""
    value_clip: float = 0.2
    """clip of the (normalised) value update (eq. 5)"""
    epochs: int = 5
    """optimisation epochs per update"""
    minibatches: int = 4
    """minibatches per epoch"""
    entropy_coef: float = 0.0
    """entropy bonus alpha (eq. 6); constant under an annealed sigma"""
    value_coef: float = 0.5
    """weight of the value loss"""
    ce_coef: float = 1.0
    """weight of the model's auxiliary (CE / reconstruction) loss (eq. 16)"""
    ce_epochs: int = 0
    """epochs of each update that train the CE module (its loss, eq. 12); after them it is fixed
    and ConsMAC computes its h once per update, so the later epochs run only the policy
    (``freeze_auxiliary``); 0 = every epoch (the paper). Other models: every epoch"""
    max_grad_norm: float = 0.5
    """gradient-norm clip"""
    reward_scale: float = 0.02
    """rewards are multiplied by this before GAE"""
    sigma_mode: str = "anneal"
    """action std: "anneal" (paper: sigma_start → sigma_end linearly) or "learned" (log-std
    parameter)"""
    sigma_start: float = 0.5
    """initial action std (paper: 0.5), in units of action_scale"""
    sigma_end: float = 0.01
    """final action std when annealing (paper: 0.01)"""
    eval_every: int = 10
    """evaluate the deterministic policy every this many updates (0 = never)"""
    eval_episodes: int = 50
    """episodes per evaluation (paper protocol: 50)"""
    checkpoint_every: int = 10
    """write the resumable checkpoint every this many updates"""
    env: EnvConfig = field(default_factory=EnvConfig)
    """the formation scenario ([env] table)"""
    model: ModelConfig = field(default_factory=ModelConfig)
    """the network ([model] table)"""

    def __post_init__(self):
        if isinstance(self.env, dict):
            self.env = _build(EnvConfig, self.env, "env")
        if isinstance(self.model, dict):
            self.model = _build(ModelConfig, self.model, "model")
        if self.algo not in MODELS:
            raise ConfigError(f"unknown algo {self.algo!r}; choose one of {', '.join(MODELS)}")
        if self.sigma_mode not in ("anneal", "learned"):
            raise ConfigError(f"sigma_mode must be 'anneal' or 'learned', got {self.sigma_mode!r}")
        for name in ("num_envs", "updates", "epochs", "minibatches", "eval_episodes", "threads"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (isinstance(self.ce_epochs, int) and 0 <= self.ce_epochs <= self.epochs):
            raise ConfigError(f"ce_epochs must be an integer from 0 (every epoch) to epochs ({self.epochs}), "
                              f"got {self.ce_epochs!r}")
        for name in ("lr", "sigma_start", "sigma_end", "reward_scale"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if (self.model.slot_hint or self.model.match_hint) and self.model.slot_spacing != self.env.spacing:
            raise ConfigError(f"model.slot_spacing ({self.model.slot_spacing}) must equal env.spacing "
                              f"({self.env.spacing}): the hint would point at the wrong formation")
        if (self.model.slot_hint or self.model.match_hint) and self.model.slot_shape != self.env.shape:
            raise ConfigError(f"model.slot_shape ({self.model.slot_shape!r}) must equal env.shape "
                              f"({self.env.shape!r}): the hint would point at the wrong formation")
        if not (0 < self.gamma <= 1 and 0 <= self.gae_lambda <= 1):
            raise ConfigError("gamma must be in (0, 1] and gae_lambda in [0, 1]")

    @property
    def action_scale(self) -> float:
        """Network actions are in units of the acceleration limit: u * accel_limit (m/s²)."""
        return float(self.env.accel_limit)

    def to_dict(self) -> dict:
        return _plain(asdict(self))


def _plain(value):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


# ---------------------------------------------------------------- field introspection
SECTIONS = {"": TrainConfig, "env": EnvConfig, "model": ModelConfig}


def field_docs(cls) -> dict[str, str]:
    """``name -> help``: the docstring under each field of the dataclass ``cls`` (a string literal
    right after the annotated assignment, as Sphinx and tyro read them), joined into one line."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs = {}
    for node, after in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _default(f):
    return f.default_factory() if f.default is MISSING else f.default


def _convert(name: str, annotation: str, value, default):
    """Check/convert one value (from TOML or the command line) against the field's type."""
    try:
        if annotation.startswith("tuple"):
            if isinstance(value, str):
                value = [v for v in value.split(",") if v.strip()]
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                value = [value]
            if not isinstance(value, (list, tuple)):
                raise TypeError
            cast = int if "int" in annotation else float
            items = [cast(v) for v in value]
            if cast is int and len(items) == 1:
                items = items * 2
            if len(items) != len(default):
                raise TypeError
            return tuple(items)
        if annotation == "bool":
            if isinstance(value, str) and value.lower() in ("true", "1", "yes", "false", "0", "no"):
                return value.lower() in ("true", "1", "yes")
            if not isinstance(value, bool):
                raise TypeError
            return value
        if annotation == "int":
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise TypeError
            return int(value)
        if annotation == "float":
            if isinstance(value, bool):
                raise TypeError
            return float(value)
        if annotation == "str":
            if not isinstance(value, str):
                raise TypeError
            return value
    except (TypeError, ValueError):
        pass
    else:
        return value
    raise ConfigError(f"{name} must be {annotation}, got {value!r}")


def _build(cls, values: dict, section: str):
    known = {f.name: f for f in fields(cls)}
    kwargs = {}
    for key, value in values.items():
        if key not in known:
            where = f"[{section}] " if section else ""
            raise ConfigError(f"unknown config field {where}{key!r}; known: {', '.join(known)}")
        f = known[key]
        kwargs[key] = value if f.type in ("EnvConfig", "ModelConfig") else _convert(key, f.type, value, _default(f))
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(str(exc)) from None


#: fields retired from the three sections (``consdecaf.policy.RETIRED_FIELDS``, docs/config.md),
#: each with the value its behaviour is now fixed to; ``config_from_dict`` drops them where they
#: hold it (a checkpoint or config.toml of an older run) and refuses any other value
RETIRED = {"": {"value_norm": True, "norm_advantages": True},
           "env": RETIRED_FIELDS["env_config"], "model": RETIRED_FIELDS["model_config"]}


def config_from_dict(data: dict) -> TrainConfig:
    """A TrainConfig from a nested dict (TOML file or checkpoint); unknown fields are errors."""
    data = dict(data)
    env, model = data.pop("env", {}), data.pop("model", {})
    if not isinstance(env, dict) or not isinstance(model, dict):
        raise ConfigError("env and model must be tables ([env], [model])")
    try:
        data, env, model = (drop_retired(values, RETIRED[section], f"[{section}] " if section else "")
                            for section, values in (("", data), ("env", env), ("model", model)))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return _build(TrainConfig, {**data, "env": env, "model": model}, "")


def load_toml(path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per field of TrainConfig, EnvConfig and ModelConfig (names are unique across them)."""
    for section, cls in SECTIONS.items():
        docs = field_docs(cls)
        group = parser.add_argument_group(f"[{section}] settings" if section else "training settings")
        for f in fields(cls):
            if f.type in ("EnvConfig", "ModelConfig"):
                continue
            default = _default(f)
            shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
            group.add_argument(f"--{f.name.replace('_', '-')}", dest=f"cfg_{section}_{f.name}", default=None,
                               metavar=f.type.split("[")[0].upper(),
                               help=f"{docs[f.name]} (default {shown})".replace("%", "%%"))


def config_from_args(args) -> TrainConfig:
    """Defaults, then ``args.config`` (TOML), then the flags given on the command line."""
    data = load_toml(args.config) if getattr(args, "config", None) else {}
    data.setdefault("env", {})
    data.setdefault("model", {})
    for key, value in vars(args).items():
        if not key.startswith("cfg_") or value is None:
            continue
        _, section, name = key.split("_", 2)
        (data[section] if section else data)[name] = value
    return config_from_dict(data)
