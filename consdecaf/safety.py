"""A decentralised separation guard on the commanded acceleration, from the local observation only.

A learned formation policy keeps its neighbours at a distance most of the time, not always (see the
collision counts of ``consdecaf eval``). Real swarms put a small safety layer between the policy
and the autopilot; this is one, and it needs nothing a drone does not already have: the relative
positions and velocities of the neighbours it sees (``consdecaf.observation``), so the same
function runs in ``FormationEnv`` evaluation (batched) and in each flight controller (batch of one).

For every visible neighbour ``j`` with ``h = d_ij - r_min`` (``d`` the distance, ``r_min`` the
separation to keep), a second-order control barrier function asks

    d̈ + 2k ḋ + k² h ≥ 0,        d̈ = (a_i - a_j)·e_ij + (|w|² - ḋ²) / d,

with ``e_ij`` the unit vector from ``j`` to ``i`` and ``w = v_i - v_j``. Both drones run the guard,
so each takes half (reciprocal avoidance): ``a_i·e_ij ≥ b_ij`` with
``b_ij = -((|w|² - ḋ²)/d + 2k ḋ + k² h) / 2``. The guard returns the acceleration nearest to the
policy's that meets these half-planes, by projecting onto the most violated one a few times, then
clipping to the per-axis limit. Far from everyone (``b`` below what the policy already does) it
returns the policy's acceleration unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from consdecaf.observation import Observation


@dataclass
class SeparationGuard:
    """Keep ``min_separation`` metres to every visible neighbour (see the module docstring)."""

    min_separation: float = 0.4  #: r_min (m); above the collision distance delta_safe (0.3 m)
    gain: float = 3.0            #: k (1/s): how early braking starts; higher reacts later and harder
    iterations: int = 4          #: projections onto the most violated constraint

    def __post_init__(self):
        if not self.min_separation > 0 or not self.gain > 0 or self.iterations < 1:
            raise ValueError(f"separation guard needs min_separation > 0, gain > 0, iterations >= 1 "
                             f"(got {self.min_separation}, {self.gain}, {self.iterations})")

    def __call__(self, obs: Observation, accel: torch.Tensor, accel_limit: float) -> torch.Tensor:
        """``accel (B, A, 2)`` (m/s², already within ``accel_limit``) → the guarded acceleration."""
        rel_p, rel_v = obs.neighbours[..., 0:2], obs.neighbours[..., 2:4]  # p_j - p_i, v_j - v_i
        d = obs.distance.clamp_min(1e-3)                                    # (B, A, K)
        e = -rel_p / d.unsqueeze(-1)                                        # from j towards i
        w = -rel_v
        d_dot = (w * e).sum(-1)
        k = self.gain
        b = -((w.square().sum(-1) - d_dot.square()) / d + 2 * k * d_dot + k * k * (d - self.min_separation)) / 2
        b = torch.where(obs.visible, b, torch.full_like(b, -torch.inf))
        a = accel
        for _ in range(self.iterations):
            violation = b - (a.unsqueeze(-2) * e).sum(-1)                  # (B, A, K), > 0: violated
            worst, j = violation.max(-1)
            step = worst.clamp_min(0).unsqueeze(-1)
            a = a + step * torch.gather(e, -2, j[..., None, None].expand(*j.shape, 1, 2)).squeeze(-2)
        return a.clamp(-accel_limit, accel_limit)


def guard_option(metres: float) -> SeparationGuard | None:
    """The guard a ``--guard M`` option asks for: None when ``M`` is 0 (off). A value the guard
    refuses raises the CLI's one-line error, naming the option."""
    if not metres:
        return None
    from consdecaf.cli import CliError

    try:
        return SeparationGuard(min_separation=metres)
    except ValueError as exc:
        raise CliError(f"--guard: {exc}") from None
