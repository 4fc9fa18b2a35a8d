"""Formation metrics: Hausdorff distance (paper eq. 1), point-to-point distance, and the oracle bound.

All point sets are ``(..., points, 2)`` tensors; masks are boolean ``(..., points)`` marking the
points that exist (active drones, valid formation slots). Leading dimensions are batch dimensions.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment


def _pairwise(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Euclidean distances ``(..., Na, Nb)`` between ``a (..., Na, 2)`` and ``b (..., Nb, 2)``."""
    # x and y planes separately: elementwise kernels beat a reduction over a size-2 axis.
    dx = a[..., 0].unsqueeze(-1) - b[..., 0].unsqueeze(-2)
    dy = a[..., 1].unsqueeze(-1) - b[..., 1].unsqueeze(-2)
    return (dx.square() + dy.square()).sqrt()


def nearest_distances(a: torch.Tensor, b: torch.Tensor, a_mask: torch.Tensor | None = None,
                      b_mask: torch.Tensor | None = None) -> torch.Tensor:
    """``min_{y in B} d(x, y)`` for every point ``x`` of ``A``: ``(..., Na)``, 0 where ``a_mask`` is off
    (each point's own share of the directed Hausdorff distance)."""
    dist = _pairwise(a, b)
    if b_mask is not None:
        dist = dist.masked_fill(~b_mask.unsqueeze(-2), math.inf)
    nearest = dist.min(dim=-1).values
    return nearest if a_mask is None else nearest.masked_fill(~a_mask, 0.0)


def min_sum_assignment(cost: torch.Tensor, row_mask: torch.Tensor | None = None,
                       col_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Partner column of every row under the min-sum assignment of ``cost (..., R, C)``, solved
    for each leading index (``scipy.optimize.linear_sum_assignment``): ``(..., R)`` long, -1 for a
    masked row or one left unmatched because fewer columns than rows exist.

    Masked rows and columns take part as padding: the problem is squared to ``S = max(R, C)`` with a
    cost ``big`` (above any sum of real costs) between a real and a padding entry and 0 between two
    padding entries, so every problem of a batch has the same shape (one contiguous array, no
    per-problem indexing) and the real rows still get exactly the rectangular optimum."""
    lead, (R, C) = cost.shape[:-2], cost.shape[-2:]
    S = max(R, C)
    flat = cost.detach().reshape(-1, R, C).cpu().double().numpy()
    N = len(flat)
    rows = (np.ones((N, R), dtype=bool) if row_mask is None
            else row_mask.detach().expand(*lead, R).reshape(N, R).cpu().numpy())
    cols = (np.ones((N, C), dtype=bool) if col_mask is None
            else col_mask.detach().expand(*lead, C).reshape(N, C).cpu().numpy())
    real_rows = np.zeros((N, S), dtype=bool)
    real_rows[:, :R] = rows
    real_cols = np.zeros((N, S), dtype=bool)
    real_cols[:, :C] = cols
    both = real_rows[:, :, None] & real_cols[:, None, :]
    square = np.zeros((N, S, S))
    square[:, :R, :C] = np.where(both[:, :R, :C], flat, 0.0)
    big = (np.abs(flat).max() if flat.size else 0.0) * S + 1.0
    square[real_rows[:, :, None] != real_cols[:, None, :]] = big
    partner = np.empty((N, S), dtype=np.int64)
    for k in range(N):
        partner[k] = linear_sum_assignment(square[k])[1]
    partner = partner[:, :R]
    matched = np.take_along_axis(both[:, :R], partner[:, :, None], axis=2)[..., 0]
    partner = np.where(matched, partner, -1)
    return torch.from_numpy(partner).to(cost.device).reshape(*lead, R)


def directed_hausdorff(a: torch.Tensor, b: torch.Tensor, a_mask: torch.Tensor | None = None,
                       b_mask: torch.Tensor | None = None) -> torch.Tensor:
    """``h(A, B) = max_{x in A} min_{y in B} d(x, y)`` over the masked points; ``(...)`` tensor.

    Empty ``A`` gives 0; empty ``B`` (with non-empty ``A``) gives ``inf``.
    """
    return nearest_distances(a, b, a_mask, b_mask).max(dim=-1).values


def hausdorff(a: torch.Tensor, b: torch.Tensor, a_mask: torch.Tensor | None = None,
              b_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Symmetric Hausdorff distance ``max(h(A,B), h(B,A))`` (paper eq. 1); ``(...)`` tensor."""
    dist = _pairwise(a, b)  # one distance matrix serves both directions
    big = torch.tensor(math.inf, dtype=dist.dtype, device=dist.device)
    d_ab = dist if b_mask is None else torch.where(b_mask.unsqueeze(-2), dist, big)
    d_ba = dist if a_mask is None else torch.where(a_mask.unsqueeze(-1), dist, big)
    h_ab = d_ab.min(dim=-1).values
    h_ba = d_ba.min(dim=-2).values
    if a_mask is not None:
        h_ab = h_ab.masked_fill(~a_mask, 0.0)
    if b_mask is not None:
        h_ba = h_ba.masked_fill(~b_mask, 0.0)
    return torch.maximum(h_ab.max(dim=-1).values, h_ba.max(dim=-1).values)


def ptp_distances(positions: torch.Tensor, targets: torch.Tensor, assignment: torch.Tensor,
                  mask: torch.Tensor | None = None) -> torch.Tensor:
    """Each drone's distance to its assigned point, ``(..., N)`` (0 where ``mask`` is False);
    the arguments as in :func:`ptp_distance`."""
    idx = assignment.long().unsqueeze(-1).expand(*assignment.shape, 2)
    assigned = torch.gather(targets, -2, idx)
    dist = (positions - assigned).square().sum(-1).sqrt()
    if mask is not None:
        dist = dist.masked_fill(~mask, 0.0)
    return dist


def ptp_distance(positions: torch.Tensor, targets: torch.Tensor, assignment: torch.Tensor,
                 mask: torch.Tensor | None = None) -> torch.Tensor:
    """Point-to-point distance under a fixed assignment (the paper's PTP baseline).

    ``positions (..., N, 2)``, ``targets (..., M, 2)``, ``assignment (..., N)`` long: drone ``i``
    flies to ``targets[assignment[i]]``. Returns the largest single-drone distance ``(...)`` — the
    same "largest move" reading as the Hausdorff distance, so the two rewards are comparable.
    """
    return ptp_distances(positions, targets, assignment, mask).max(dim=-1).values


# --------------------------------------------------------------------------------------------
# Oracle bound: the centralized lower bound on the largest single-drone move.
# --------------------------------------------------------------------------------------------

def _circles(diffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Candidate enclosing circles from a pair or triple of points: centres ``(2,)``, radius."""
    if len(diffs) == 2:
        centre = diffs.mean(axis=0)
        return centre, float(np.linalg.norm(diffs[0] - centre))
    (ax, ay), (bx, by), (cx, cy) = diffs
    d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    if abs(d) < 1e-12:
        return None, math.inf
    ux = ((ax**2 + ay**2) * (by - cy) + (bx**2 + by**2) * (cy - ay) + (cx**2 + cy**2) * (ay - by)) / d
    uy = ((ax**2 + ay**2) * (cx - bx) + (bx**2 + by**2) * (ax - cx) + (cx**2 + cy**2) * (bx - ax)) / d
    centre = np.array([ux, uy])
    return centre, float(np.linalg.norm(diffs[0] - centre))


def _has_perfect_matching(allowed: np.ndarray) -> bool:
    if not (allowed.any(axis=1).all() and allowed.any(axis=0).all()):
        return False
    rows, cols = linear_sum_assignment(~allowed)  # cost 0 where allowed
    return bool(allowed[rows, cols].all())


def _oracle_one(p: np.ndarray, q: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Exact bottleneck move for one swarm: returns (radius, assignment, translation).

    For a fixed assignment the best translation is the centre of the smallest circle enclosing
    the difference vectors ``p_i - q_sigma(i)``; that circle is fixed by two or three of them.
    So every circle through two or three difference vectors (with distinct drones and slots) is a
    candidate; in increasing radius, the first one under which a perfect matching of drones to
    slots fits inside the circle is the optimum (feasibility via ``linear_sum_assignment``).
    """
    n = len(p)
    diff = p[:, None, :] - q[None, :, :]  # (n, n, 2): drone i to slot j
    candidates = []
    pairs = [(i, j) for i in range(n) for j in range(n)]
    for k in (2, 3):
        for combo in itertools.combinations(pairs, k):
            drones = {c[0] for c in combo}
            slots = {c[1] for c in combo}
            if len(drones) < k or len(slots) < k:
                continue
            centre, radius = _circles(np.array([diff[i, j] for i, j in combo]))
            if centre is not None:
                candidates.append((radius, centre))
    candidates.sort(key=lambda c: c[0])
    for radius, centre in candidates:
        dist = np.linalg.norm(diff - centre, axis=-1)
        allowed = dist <= radius * (1 + 1e-9) + 1e-9
        if _has_perfect_matching(allowed):
            rows, cols = linear_sum_assignment(np.where(allowed, dist, 1e9))
            return radius, cols, centre
    raise RuntimeError("no feasible candidate circle (should not happen)")  # pragma: no cover


def _move_time(dist: np.ndarray, direction: np.ndarray, accel_limit: float,
               speed_limit: float | None) -> np.ndarray:
    """Rest-to-rest time of straight moves under a per-axis acceleration clip (bang-bang)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        axis_share = np.abs(direction).max(axis=-1)
        accel = np.where(axis_share > 0, accel_limit / np.maximum(axis_share, 1e-12), accel_limit)
    t = 2.0 * np.sqrt(dist / accel)
    if speed_limit is not None:
        cruise = dist > speed_limit**2 / accel  # reaches the speed limit: accelerate, cruise, brake
        t = np.where(cruise, dist / speed_limit + speed_limit / accel, t)
    return t


def oracle_bound(positions: torch.Tensor, n: int | None = None, mask: torch.Tensor | None = None,
                 spacing: float = 1.0, accel_limit: float = 0.5, speed_limit: float | None = None,
                 targets: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Centralized lower bound on forming the shape from ``positions (..., N, 2)``.

    The oracle knows every position, may translate the shape anywhere and assigns drones to slots
    so that the largest single-drone move is as small as possible (bottleneck assignment). Returns
    a dict of ``(...)`` tensors: ``distance`` (that largest move, m), ``mean_distance`` (mean move
    per drone under the same assignment), ``time`` (rest-to-rest time of the largest-time move of
    that assignment with per-axis acceleration clip ``accel_limit`` m/s² and optional
    ``speed_limit`` m/s), and ``assignment`` (slot per drone, -1 for masked drones).

    ``n`` defaults to the number of active drones of each swarm; ``targets`` overrides the shape.
    """
    from consdecaf.formations import formation

    pos = positions.detach().double().cpu().numpy()
    batch_shape = pos.shape[:-2]
    flat = pos.reshape(-1, pos.shape[-2], 2)
    m = (np.ones(flat.shape[:2], dtype=bool) if mask is None
         else mask.detach().cpu().numpy().reshape(flat.shape[:2]).astype(bool))
    out = {k: np.zeros(len(flat)) for k in ("distance", "mean_distance", "time")}
    assignment = -np.ones(flat.shape[:2], dtype=np.int64)
    for b in range(len(flat)):
        p = flat[b][m[b]]
        count = len(p) if n is None else n
        if len(p) != count:
            raise ValueError(f"n={count} but swarm {b} has {len(p)} active drones")
        q = (formation(count, spacing).double().numpy() if targets is None
             else targets.detach().double().cpu().numpy())
        radius, cols, shift = _oracle_one(p, q)
        moves = q[cols] + shift - p
        dist = np.linalg.norm(moves, axis=-1)
        direction = moves / np.maximum(dist[:, None], 1e-12)
        out["distance"][b] = radius
        out["mean_distance"][b] = dist.mean()
        out["time"][b] = _move_time(dist, direction, accel_limit, speed_limit).max()
        assignment[b, np.flatnonzero(m[b])] = cols
    result = {k: torch.from_numpy(v.reshape(batch_shape)).to(positions.dtype) for k, v in out.items()}
    result["assignment"] = torch.from_numpy(assignment.reshape(*batch_shape, -1))
    return result
