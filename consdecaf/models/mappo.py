"""Plain MAPPO actor: a 2-layer MLP on the local observation o_i, no communication; and the
``mappo_relay`` ablation, the same actor whose only messages are the relayed rank consensus."""

from __future__ import annotations

from consdecaf.observation import Observation

from .base import POLICY_GAIN, FormationModel, mlp


class MAPPOActor(FormationModel):
    uses_messages = False

    def __init__(self, n_max, config=None):
        super().__init__(n_max, config)
        self.actor = mlp(self.obs_size, self.config.hidden, 2, out_gain=POLICY_GAIN)

    def forward(self, obs: Observation, agent_index=None):
        action_mean = self.actor(self.encode_observation(obs, agent_index))
        # with the relay, an empty learned message that ``finish`` extends by the relayed numbers
        message = action_mean.new_zeros(*action_mean.shape[:2], 0) if self.relay is not None else None
        return self.finish(obs, action_mean, message, None, None)


class MAPPORelayActor(MAPPOActor):
    """Ablation: the MAPPO actor plus the relayed rank and swarm-size consensus
    (``relay.relay_consensus``) as its only messages — what the consensus alone buys, without
    learned messages."""

    uses_messages = True
    relay_only = True
