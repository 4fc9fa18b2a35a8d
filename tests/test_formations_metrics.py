import itertools
import math

import numpy as np
import pytest
import torch
from scipy.spatial.distance import directed_hausdorff as scipy_directed

from consdecaf.formations import SHAPES, formation, formation_radius, formation_table, shape_name
from consdecaf.metrics import ORACLE_TOL, directed_hausdorff, enclosing_circle, hausdorff, oracle_bound, ptp_distance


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


@pytest.mark.parametrize("shape", SHAPES)
def test_every_shape_for_every_n_up_to_64(shape):
    """n points, centroid at the origin, no two closer than the spacing (and some pair exactly at
    it: cut from the lattice, not spread out), the same points on every call."""
    for n in range(2, 65):
        pts = formation(n, spacing=1.5, dtype=torch.float64, shape=shape)
        assert pts.shape == (n, 2)
        assert torch.allclose(pts.mean(0), torch.zeros(2, dtype=torch.float64), atol=1e-12)
        d = torch.cdist(pts, pts) + torch.eye(n, dtype=torch.float64) * 1e9
        assert d.min().item() == pytest.approx(1.5, rel=1e-9), (shape, n)
        assert torch.equal(pts, formation(n, spacing=1.5, dtype=torch.float64, shape=shape))


def test_the_default_table_is_unchanged_and_the_shapes_look_like_their_names():
    # default: the named shapes at 5..8 (the 5-wedge is the general wedge's), rings elsewhere
    assert torch.equal(formation(5), formation(5, shape="wedge"))
    for n in (2, 3, 4, 9, 16, 64):
        assert torch.equal(formation(n), formation(n, shape="ring"))
        assert torch.equal(formation(n, shape="circle"), formation(n, shape="ring"))
    assert formation(7)[:, 1].max() == pytest.approx(math.sqrt(3) / 2, abs=1e-6)  # hexagon, flat top
    line = formation(6, shape="line")
    assert torch.all(line[:, 1] == 0) and line[:, 0].max() - line[:, 0].min() == pytest.approx(5.0)
    grid = formation(16, shape="grid")  # a 4 x 4 block
    assert len(torch.unique(grid[:, 0])) == 4 and len(torch.unique(grid[:, 1])) == 4
    wedge = formation(9, shape="wedge")  # apex in front, then pairs symmetric about x = 0
    assert wedge[0, 1] == wedge[:, 1].max() and wedge[0, 0].abs() < 1e-6
    assert torch.allclose(wedge[1::2, 0], -wedge[2::2, 0]) and torch.allclose(wedge[1::2, 1], wedge[2::2, 1])
    assert formation_radius(16, shape="ring") == pytest.approx(1 / (2 * math.sin(math.pi / 16)), rel=1e-6)
    assert [shape_name(16, s) for s in ("default", "circle", "grid")] == ["16-ring", "16-ring", "16-grid"]
    targets, valid = formation_table(12, shape="grid")
    assert torch.equal(targets[10, :10], formation(10, shape="grid")) and valid[10].sum() == 10


def test_unknown_shape_is_one_clear_error():
    with pytest.raises(ValueError, match="unknown formation shape 'star'; use one of default"):
        formation(5, shape="star")
    from training.env import EnvConfig

    with pytest.raises(ValueError, match="unknown formation shape"):
        EnvConfig(shape="star")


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
        # attained by an assignment and a translation, so never below the optimum; certified
        # within ORACLE_TOL above it
        assert expected - 1e-7 <= bound["distance"][k].item() <= expected + ORACLE_TOL + 1e-7
        assert bound["lower"][k].item() <= expected + 1e-7 and bool(bound["exact"][k])


def test_oracle_large_swarms_are_exact_and_attained():
    """At n = 32 (ring and grid, the spawn grown as EnvConfig.for_swarm grows it) the bound is
    certified exact, and the returned assignment and translation move no drone farther."""
    gen = torch.Generator().manual_seed(11)
    positions = (torch.rand(2, 32, 2, generator=gen, dtype=torch.float64) * 2 - 1) * 4.0
    for shape in ("default", "grid"):
        bound = oracle_bound(positions, shape=shape)
        assert bool(bound["exact"].all()) and torch.all(bound["distance"] - bound["lower"] <= ORACLE_TOL * 1.01)
        q = formation(32, dtype=torch.float64, shape=shape)
        for k in range(2):
            assignment = bound["assignment"][k]
            assert sorted(assignment.tolist()) == list(range(32))
            # the best translation for this assignment moves no drone farther than the bound
            _, radius = enclosing_circle((positions[k] - q[assignment]).numpy())
            assert bound["distance"][k].item() - ORACLE_TOL <= radius <= bound["distance"][k].item() + 1e-12


def test_oracle_out_of_budget_is_a_certified_interval():
    """With too few cells the branch and bound stops: the reported move is still attained (above
    the optimum), ``lower`` is still below it, and ``exact`` says it is not exact."""
    gen = torch.Generator().manual_seed(5)
    positions = torch.rand(2, 5, 2, generator=gen, dtype=torch.float64) * 4 - 2
    full, cut = oracle_bound(positions), oracle_bound(positions, budget=1)
    q = formation(5, dtype=torch.float64).numpy()
    for k in range(2):
        expected = _brute_force_bound(positions[k].numpy(), q)
        assert cut["lower"][k].item() <= expected + 1e-7 <= cut["distance"][k].item() + 2e-7
        assert not bool(cut["exact"][k]) or cut["distance"][k] - cut["lower"][k] <= ORACLE_TOL * 1.01
    assert not bool(cut["exact"].all()) and bool(full["exact"].all())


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
