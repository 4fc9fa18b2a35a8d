import itertools
import math

import numpy as np
import pytest
import torch
from scipy.spatial.distance import directed_hausdorff as scipy_directed

from consdecaf.formations import formation, formation_table, shape_name
from consdecaf.metrics import directed_hausdorff, hausdorff, oracle_bound, ptp_distance


@pytest.mark.parametrize("n", range(2, 13))
def test_formation_centred_and_spaced(n):
    pts = formation(n, spacing=1.5, dtype=torch.float64)
    assert pts.shape == (n, 2)
    assert torch.allclose(pts.mean(0), torch.zeros(2, dtype=torch.float64), atol=1e-12)
    d = torch.cdist(pts, pts) + torch.eye(n, dtype=torch.float64) * 1e9
    assert d.min().item() == pytest.approx(1.5, rel=1e-9)  # no two slots closer than the spacing


def test_named_shapes_and_table():
    assert [shape_name(n) for n in (5, 6, 7, 8)] == ["wedge", "triangle", "hexagon", "arrowhead"]
    targets, valid = formation_table(8)
    for n in range(2, 9):
        assert valid[n].sum() == n
        assert torch.equal(targets[n, :n], formation(n))
        assert torch.all(targets[n, n:] == 0)


@pytest.mark.parametrize("bad", [1, 0, -3, 2.5, True, "5"])
def test_formation_rejects_bad_n(bad):
    with pytest.raises(ValueError, match="n must be"):
        formation(bad)


def test_formation_rejects_bad_spacing():
    with pytest.raises(ValueError, match="spacing"):
        formation(5, spacing=-1.0)


def test_hausdorff_matches_scipy():
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = rng.normal(size=(rng.integers(1, 9), 2))
        b = rng.normal(size=(rng.integers(1, 9), 2))
        expected = max(scipy_directed(a, b)[0], scipy_directed(b, a)[0])
        ta, tb = torch.from_numpy(a), torch.from_numpy(b)
        assert hausdorff(ta, tb).item() == pytest.approx(expected, abs=1e-12)
        assert directed_hausdorff(ta, tb).item() == pytest.approx(scipy_directed(a, b)[0], abs=1e-12)


def test_hausdorff_permutation_zero_masks_and_batching():
    gen = torch.Generator().manual_seed(1)
    a = torch.randn(6, 8, 2, generator=gen, dtype=torch.float64)
    perm = a[:, torch.randperm(8, generator=gen)]
    assert torch.allclose(hausdorff(a, perm), torch.zeros(6, dtype=torch.float64))
    # Masks: garbage in masked-out rows must not matter, and batched equals looped.
    b = torch.randn(6, 8, 2, generator=gen, dtype=torch.float64)
    a_mask = torch.rand(6, 8, generator=gen) > 0.3
    b_mask = torch.rand(6, 8, generator=gen) > 0.3
    a_mask[:, 0] = b_mask[:, 0] = True
    junk_a = torch.where(a_mask.unsqueeze(-1), a, torch.full_like(a, 1e6))
    junk_b = torch.where(b_mask.unsqueeze(-1), b, torch.full_like(b, -1e6))
    batched = hausdorff(junk_a, junk_b, a_mask, b_mask)
    for k in range(6):
        looped = hausdorff(a[k][a_mask[k]], b[k][b_mask[k]])
        assert batched[k].item() == pytest.approx(looped.item(), abs=1e-12)


def test_ptp_distance_is_largest_assigned_move():
    pos = torch.tensor([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]])
    tgt = torch.tensor([[0.0, 1.0], [1.0, 0.5], [9.0, 9.0]])
    assignment = torch.tensor([0, 1, 2])
    assert ptp_distance(pos, tgt, assignment).item() == pytest.approx(math.hypot(4, 4))
    mask = torch.tensor([True, True, False])
    assert ptp_distance(pos, tgt, assignment, mask).item() == pytest.approx(1.0)


def _brute_force_bound(p: np.ndarray, q: np.ndarray) -> float:
    """min over assignments of the smallest enclosing circle of p_i - q_sigma(i), by a fine solver."""
    from scipy.optimize import minimize

    best = math.inf
    for perm in itertools.permutations(range(len(p))):
        diff = p - q[list(perm)]
        # Minimax centre: minimise the max distance (convex), started from the mean, polished.
        f = lambda c: np.max(np.linalg.norm(diff - c, axis=1))  # noqa: E731
        res = minimize(f, diff.mean(0), method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12})
        best = min(best, res.fun)
    return best


@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_oracle_bound_equals_brute_force(n):
    gen = torch.Generator().manual_seed(n)
    positions = torch.rand(3, n, 2, generator=gen, dtype=torch.float64) * 4 - 2
    bound = oracle_bound(positions)
    q = formation(n, dtype=torch.float64).numpy()
    for k in range(3):
        expected = _brute_force_bound(positions[k].numpy(), q)
        assert bound["distance"][k].item() == pytest.approx(expected, abs=1e-6)


def test_oracle_bound_never_above_any_assignment():
    gen = torch.Generator().manual_seed(7)
    positions = torch.rand(4, 7, 2, generator=gen, dtype=torch.float64) * 4 - 2
    bound = oracle_bound(positions)
    q = formation(7, dtype=torch.float64)
    for k in range(4):
        centroid_shift = positions[k].mean(0)  # any translation is allowed; try the centroid one
        for _ in range(30):
            assignment = torch.randperm(7, generator=gen)
            move = ptp_distance(positions[k], q + centroid_shift, assignment)
            assert bound["distance"][k].item() <= move.item() + 1e-9
        # the reported assignment achieves the bound under its translation
        assert bound["mean_distance"][k] <= bound["distance"][k] + 1e-9
        assert sorted(bound["assignment"][k].tolist()) == list(range(7))


def test_oracle_time_is_bang_bang():
    # Two drones already in shape except a translation: no move at all.
    q = formation(2, dtype=torch.float64)
    bound = oracle_bound((q + 3.0).unsqueeze(0))
    assert bound["distance"].item() == pytest.approx(0.0, abs=1e-9)
    assert bound["time"].item() == pytest.approx(0.0, abs=1e-6)
    # One axis-aligned move of d metres at a m/s²: 2 sqrt(d / a) from rest to rest.
    p = torch.tensor([[[0.0, -0.5], [0.0, 2.5]]], dtype=torch.float64)  # slots at (0, ±0.5)
    bound = oracle_bound(p, accel_limit=0.5)
    d = bound["distance"].item()
    assert d == pytest.approx(1.0, abs=1e-9)
    assert bound["time"].item() == pytest.approx(2 * math.sqrt(1.0 / 0.5), rel=1e-6)
