"""The separation guard (consdecaf.safety): leaves free flight alone, keeps drones apart when the
commanded accelerations would make them collide, and sees only what the observation holds."""

import numpy as np
import pytest
import torch

from consdecaf.observation import build_observation
from consdecaf.safety import SeparationGuard

DEST = torch.tensor([0.0, 10.0])


def fly_pair(guard, start_gap=3.0, speed=2.0, steps=40, dt=0.1, limit=2.0, delta_obs=3.5):
    """Two drones flying head-on at each other, each commanding full acceleration towards the other;
    a double integrator with the env's clips. Returns the smallest distance reached."""
    pos = torch.tensor([[[-start_gap / 2, 0.0], [start_gap / 2, 0.0]]])
    vel = torch.tensor([[[speed, 0.0], [-speed, 0.0]]])
    active = torch.ones(1, 2, dtype=torch.bool)
    closest = float("inf")
    for _ in range(steps):
        obs = build_observation(pos, vel, active, DEST, delta_obs, n_max=4, with_global=False)
        accel = torch.tensor([[[limit, 0.0], [-limit, 0.0]]])
        if guard is not None:
            accel = guard(obs, accel, limit)
        vel = (vel + accel * dt)
        vel = vel * (2.0 / vel.norm(dim=-1, keepdim=True).clamp_min(2.0))  # speed limit 2 m/s
        pos = pos + vel * dt
        closest = min(closest, float((pos[0, 0] - pos[0, 1]).norm()))
    return closest


def test_head_on_drones_collide_without_the_guard_and_keep_the_separation_with_it():
    assert fly_pair(None) < 0.3
    assert fly_pair(SeparationGuard(min_separation=0.4)) > 0.3


def test_free_flight_is_left_alone():
    pos = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [0.0, 2.5]]])
    vel = torch.tensor([[[0.5, 0.0], [0.5, 0.0], [0.0, 0.3]]])  # nobody closing in fast
    obs = build_observation(pos, vel, torch.ones(1, 3, dtype=torch.bool), DEST, 3.0, n_max=5, with_global=False)
    accel = torch.tensor([[[0.3, -0.2], [1.0, 0.5], [-0.4, 0.1]]])
    assert torch.equal(SeparationGuard()(obs, accel, 2.0), accel)


def test_neighbours_out_of_range_are_not_avoided():
    """Closing fast but beyond delta_obs: the drone cannot know, so the guard does nothing."""
    pos = torch.tensor([[[0.0, 0.0], [1.2, 0.0]]])
    vel = torch.tensor([[[2.0, 0.0], [-2.0, 0.0]]])
    accel = torch.tensor([[[2.0, 0.0], [-2.0, 0.0]]])
    guard = SeparationGuard()
    blind = build_observation(pos, vel, torch.ones(1, 2, dtype=torch.bool), DEST, 1.0, n_max=3, with_global=False)
    seeing = build_observation(pos, vel, torch.ones(1, 2, dtype=torch.bool), DEST, 3.0, n_max=3, with_global=False)
    assert torch.equal(guard(blind, accel, 2.0), accel)
    out = guard(seeing, accel, 2.0)
    assert out[0, 0, 0] < 0 < out[0, 1, 0]  # both brake, symmetrically (reciprocal halves)
    assert torch.allclose(out[0, 0], -out[0, 1])


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="min_separation > 0"):
        SeparationGuard(min_separation=0.0)


def test_obstacles_reach_the_guard_but_not_the_policy():
    """A drone the policy no longer counts (gone silent, leaving: ``bridge.agent``) is still kept
    clear of: ``Policy.step``'s obstacles go into the guard's observation only."""
    from consdecaf.policy import load_policy

    policy = load_policy("classical")
    policy.guard = SeparationGuard(min_separation=0.4)
    own_p, own_v, dest = np.zeros(2), np.array([1.0, 0.0]), (5.0, 0.0)   # flying east, towards the destination
    empty = np.zeros((0, 2))
    free, _ = policy.step(own_p, own_v, empty, empty, None, dest)
    policy.reset()
    guarded, _ = policy.step(own_p, own_v, empty, empty, None, dest,
                             obstacles=(np.array([[0.6, 0.0]]), np.zeros((1, 2))))   # at rest, 0.6 m ahead
    assert free[0] > 0 and guarded[0] < -1.0          # brakes hard for what it was not told to count
    policy.guard = None
    policy.reset()
    unguarded, _ = policy.step(own_p, own_v, empty, empty, None, dest,
                               obstacles=(np.array([[0.6, 0.0]]), np.zeros((1, 2))))
    np.testing.assert_allclose(unguarded, free)        # without a guard, obstacles change nothing
