"""Switch a policy's hand-coded inputs off at inference, one at a time, to see what carries it.

A formation network here is fed more than the paper's observation: a match or slot hint (its own
formation point), a relayed rank and swarm size or a flooded map, a local-rank one-hot; and
ConsMAC's learned message channels and aggregated vector ``h``. ``ablated(model, switches)``
turns the named ones off for the forwards inside the ``with`` block, without touching the
weights or forking the model code:

=========  ==========================================================================================
switch     what the model sees instead
=========  ==========================================================================================
hint       the slot / match hint features read zero (as for a drone standing on its point)
relay      the relayed rank and swarm size (``relay_consensus``, or read off the ``relay_map``) are
           replaced by what the drone knows alone: its rank among, and the count of, itself and the
           neighbours it sees; the match hint then matches to the formation of that count
messages   the learned message channels read zero, those received and the drone's own fed back
           (relayed channels untouched)
h          ConsMAC's aggregated vector ``h`` (eqs. 9-10) is zero, so the message is ``E_o`` alone
rank       the local-rank one-hot (``rank_feature``, or the fallback of a relay without messages)
           reads zero
=========  ==========================================================================================

``switches_of(model)`` lists those the model has. The first three act inside
``FormationModel.encode_observation`` (``FormationModel.ablations``); ``messages`` and ``h`` are
forward hooks, removed when the block ends. The separation guard is not a model input: the
ablation experiment (``consdecaf experiment ablate``) evaluates it on and off separately.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import replace

import torch

from consdecaf.models.base import FormationModel

SWITCHES: dict[str, str] = {
    "hint": "match/slot hint zeroed",
    "relay": "relay/map replaced by local estimates",
    "messages": "learned message channels zeroed",
    "h": "aggregated vector h zeroed",
    "rank": "local-rank one-hot zeroed",
}


def _has(model: FormationModel, switch: str) -> bool:
    if getattr(model, "ablation_inputs", None) is not None and switch not in model.ablation_inputs:
        return False
    return {"hint": model.hint is not None, "relay": model.relay is not None,
            "messages": model.learned_size > 0, "h": _h_layer(model) is not None,
            "rank": bool(model.local_rank_input)}[switch]


def _h_layer(model: FormationModel):
    """The layer whose output is ConsMAC's ``h`` (the attention's output projection), or None."""
    from consdecaf.models.consmac import ConsMAC

    return model.attention.w_o if isinstance(model, ConsMAC) else None


def switches_of(model: FormationModel) -> list[str]:
    """The switches of ``SWITCHES`` that ``model`` has an input for, in that order."""
    return [s for s in SWITCHES if _has(model, s)]


def _silence_learned(model: FormationModel):
    def hook(module, args):
        obs, *rest = args
        M = model.learned_size

        def zero(x):
            if x is None:
                return None
            x = x.clone()
            x[..., :M] = 0.0
            return x

        return (replace(obs, messages=zero(obs.messages), own_message=zero(obs.own_message)), *rest)

    return hook


@contextmanager
def ablated(model: FormationModel, switches):
    """Run ``model`` with ``switches`` (names of ``SWITCHES``) off inside the block; ``ValueError``
    for a switch the model does not have (its input would not exist, the row would be a no-op)."""
    switches = list(switches)
    missing = [s for s in switches if s not in SWITCHES or not _has(model, s)]
    if missing:
        raise ValueError(f"{type(model).__name__} has no input to switch off for {', '.join(missing)}; "
                         f"it has: {', '.join(switches_of(model)) or 'none'}")
    handles = []
    before = model.ablations
    try:
        model.ablations = frozenset(s for s in switches if s in ("hint", "relay", "rank"))
        if "messages" in switches:
            handles.append(model.register_forward_pre_hook(_silence_learned(model)))
        if "h" in switches:
            handles.append(_h_layer(model).register_forward_hook(lambda m, i, out: torch.zeros_like(out)))
        yield model
    finally:
        model.ablations = before
        for h in handles:
            h.remove()
