"""Formation networks behind a small registry: a new baseline is one file plus one line here.

Every model consumes one ``Observation`` and returns
``(action_mean, next_message, h, global_estimate_or_None)``; see ``base.py``.
"""

from __future__ import annotations

from .base import Critic, FormationModel, ModelConfig, consensus_loss, layer_init, mlp
from .consmac import ConsMAC, ConsMACNoCE
from .mappo import MAPPOActor, MAPPORelayActor
from .masia import MASIA
from .tarmac import TarMAC, TarMACCE

MODELS: dict[str, type[FormationModel]] = {
    "consmac": ConsMAC,
    "consmac_no_ce": ConsMACNoCE,
    "tarmac": TarMAC,
    "tarmac_ce": TarMACCE,
    "masia": MASIA,
    "mappo": MAPPOActor,
    "mappo_relay": MAPPORelayActor,
}


def build_model(name: str, n_max: int, config: ModelConfig | None = None) -> FormationModel:
    """The registered model ``name`` for ``n_max`` agent slots."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; choose one of {', '.join(MODELS)}")
    return MODELS[name](n_max, config)


__all__ = ["MODELS", "build_model", "ModelConfig", "FormationModel", "Critic", "consensus_loss",
           "layer_init", "mlp"]
