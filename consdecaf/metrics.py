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

ORACLE_TOL = 1e-5  #: the oracle's certified gap (m): its largest move is at most this above the optimum
ORACLE_BUDGET = 100_000  #: cells the oracle's branch and bound may test before it settles for an interval


def _perfect_matching(allowed: np.ndarray) -> np.ndarray | None:
    """Slot of every drone in a perfect matching of the allowed pairs ``(n, n)`` bool, or None
    (``linear_sum_assignment`` at cost 0 where allowed: a few microseconds at these sizes)."""
    rows, cols = linear_sum_assignment(~allowed)
    return cols if allowed[rows, cols].all() else None


def _bottleneck(cost: np.ndarray) -> tuple[float, np.ndarray]:
    """Bottleneck assignment of a square ``cost``: the smallest largest cost of a perfect matching
    and one matching attaining it (bisection over the distinct costs, feasibility by matching)."""
    values = np.unique(cost)
    lo = int(np.searchsorted(values, max(cost.min(axis=1).max(), cost.min(axis=0).max())))
    hi = len(values) - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if _perfect_matching(cost <= values[mid]) is not None:
            hi = mid
        else:
            lo = mid + 1
    return float(values[lo]), _perfect_matching(cost <= values[lo])


def _circles(points: np.ndarray, pairs: np.ndarray, triples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Circles through two (diametral) or three (circumcircle) of ``points (m, 2)``: centres
    ``(c, 2)`` and radii ``(c,)``, for index rows ``pairs (c2, 2)`` and ``triples (c3, 3)``;
    collinear triples get radius inf."""
    a, b = points[pairs[:, 0]], points[pairs[:, 1]]
    centres, radii = [(a + b) / 2], [np.linalg.norm(a - b, axis=-1) / 2]
    if len(triples):
        (ax, ay), (bx, by), (cx, cy) = (points[triples[:, k]].T for k in range(3))
        d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
        ok = np.abs(d) > 1e-12
        d = np.where(ok, d, 1.0)
        a2, b2, c2 = ax**2 + ay**2, bx**2 + by**2, cx**2 + cy**2
        centre = np.stack([(a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d,
                           (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d], axis=-1)
        centres.append(centre)
        radii.append(np.where(ok, np.linalg.norm(points[triples[:, 0]] - centre, axis=-1), np.inf))
    return np.concatenate(centres), np.concatenate(radii)


def enclosing_circle(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Smallest circle enclosing ``points (m, 2)``: ``(centre (2,), radius)``. It passes through two
    or three vertices of the convex hull (``scipy.spatial.ConvexHull``), so it is the smallest of
    those circles that holds every hull vertex."""
    from scipy.spatial import ConvexHull, QhullError

    pts = np.unique(points, axis=0)
    if len(pts) == 1:
        return pts[0], 0.0
    try:
        pts = pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):
        pass  # collinear: every point is a candidate, and the two ends win
    m = len(pts)
    pairs = np.stack(np.triu_indices(m, 1), axis=-1)
    triples = np.array([t for t in itertools.combinations(range(m), 3)], dtype=np.int64).reshape(-1, 3)
    centres, radii = _circles(pts, pairs, triples)
    far = np.linalg.norm(pts[None] - centres[:, None], axis=-1).max(axis=1)
    holds = far <= radii * (1 + 1e-9) + 1e-12
    best = np.flatnonzero(holds)[np.argmin(radii[holds])]
    return centres[best], float(radii[best])


def _local_search(diff: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """A good feasible bottleneck move (an upper bound on the optimum): alternately the assignment
    for a fixed translation (bottleneck, ties broken by the least sum of squared moves) and the
    translation for that assignment (centre of the smallest enclosing circle of its moves), from
    two starts: the centroids aligned, and the least-squares assignment's circle."""
    n = len(diff)
    rows = np.arange(n)
    centroid = diff.reshape(-1, 2).mean(axis=0)
    _, cols = linear_sum_assignment(np.linalg.norm(diff - centroid, axis=-1) ** 2)
    best = (math.inf, cols, centroid)
    for centre in (centroid, enclosing_circle(diff[rows, cols])[0]):
        previous = math.inf
        for _ in range(100):
            cost = np.linalg.norm(diff - centre, axis=-1)
            value, _ = _bottleneck(cost)
            allowed = cost <= value * (1 + 1e-12) + 1e-12
            _, cols = linear_sum_assignment(np.where(allowed, cost**2, 1e18))
            centre, radius = enclosing_circle(diff[rows, cols])
            if radius < best[0]:
                best = (radius, cols, centre)
            if radius >= previous - 1e-12:
                break
            previous = radius
    return best


def _cell_bounds(dx: np.ndarray, dy: np.ndarray, centres: np.ndarray, half: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """For square cells of translations (``centres (c, 2)``, half side ``half``): the squared
    distance from every move (``dx, dy (n, n)``: drone i to slot j) to the nearest translation of
    the cell ``(c, n, n)`` (no translation in the cell moves drone i to slot j by less), and the
    cheap lower bound of the cell's bottleneck move ``(c,)``: every drone and every slot needs a
    partner. (x and y in separate planes: numpy reduces a size-2 last axis slowly.)"""
    gx = np.maximum(np.abs(dx[None] - centres[:, 0, None, None]) - half, 0.0)
    gy = np.maximum(np.abs(dy[None] - centres[:, 1, None, None]) - half, 0.0)
    near2 = np.square(gx, out=gx)
    near2 += np.square(gy, out=gy)
    lower = np.maximum(near2.min(axis=2).max(axis=1), near2.min(axis=1).max(axis=1))
    return near2, np.sqrt(lower)


FINISH_PAIRS = 60  #: at most this many critical moves: the region left is searched through its circles


def _finish(diff: np.ndarray, cells: np.ndarray, half: float, best: float, tol: float):
    """The optimum inside the region the cells ``(c, 2)`` of half side ``half`` cover, exactly,
    when few moves can be critical there: ``(radius, centre)`` of a better circle, ``(best, None)``
    if there is none, or None when too many moves could be critical (keep branching).

    The optimal circle inside the region passes through two or three moves ``d_ij`` at distance
    ``r*`` from its centre, so each lies within the region's radius of ``r*`` from the region's
    centre: only those moves are candidates. Circles through two or three of them (distinct drones,
    distinct slots) no larger than ``best`` are tried in increasing radius; the first that holds a
    perfect matching is the optimum (the search the oracle used to run over every move)."""
    n = len(diff)
    lo, hi = cells.min(axis=0) - half, cells.max(axis=0) + half
    centre, reach = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
    dist = np.linalg.norm(diff - centre, axis=-1).ravel()
    critical = np.flatnonzero((dist >= best - tol - reach) & (dist <= best + reach))
    if len(critical) > FINISH_PAIRS:
        return None
    drone, slot = np.divmod(critical, n)
    points = diff.reshape(-1, 2)[critical]
    m = len(critical)
    apart = (drone[:, None] != drone[None]) & (slot[:, None] != slot[None])
    pairs = np.argwhere(np.triu(apart, 1))
    triples = np.array([t for t in itertools.combinations(range(m), 3)
                        if apart[t[0], t[1]] and apart[t[0], t[2]] and apart[t[1], t[2]]],
                       dtype=np.int64).reshape(-1, 3)
    centres, radii = _circles(points, pairs, triples)
    small = radii < best
    centres, radii = centres[small], radii[small]
    order = np.argsort(radii, kind="stable")
    for start in range(0, len(order), 512):
        chunk = order[start:start + 512]
        near = np.linalg.norm(diff[None] - centres[chunk, None, None], axis=-1)
        allowed = near <= (radii[chunk] * (1 + 1e-9) + 1e-12)[:, None, None]
        possible = allowed.any(axis=2).all(axis=1) & allowed.any(axis=1).all(axis=1)
        for k in np.flatnonzero(possible):
            if _perfect_matching(allowed[k]) is not None:
                return float(radii[chunk[k]]), centres[chunk[k]]
    return best, None


def _oracle_one(p: np.ndarray, q: np.ndarray, tol: float = ORACLE_TOL, budget: int = ORACLE_BUDGET
                ) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Bottleneck move for one swarm: ``(radius, assignment, translation, lower)``.

    The shape may be translated by any ``t``; the largest move of the best assignment for a given
    ``t``, ``f(t)``, is what the oracle minimises. ``f`` is 1-Lipschitz, so a branch and bound over
    square cells of translations finds its minimum: a cell is dropped once no translation in it
    can beat the best move found by ``tol`` (no perfect matching of drones to slots fits within
    ``best - tol`` of the cell), the survivors are split in four, and the best move is improved at
    their centres (the assignment there, translated to the centre of the smallest circle enclosing
    its moves). When every cell is dropped the result is within ``tol`` of the optimum
    (``lower = radius - tol``). Where many cells survive (a long shallow valley of ``f``: an optimum
    fixed by two diametral moves) and few moves can be critical in the region they cover, that
    region is searched exactly instead (``_finish``; ``lower = radius``). Should more than ``budget`` cells be tested, it stops: ``radius`` is then the best move found
    (attained by ``assignment`` and ``translation``, so an upper bound on the oracle) and ``lower``
    a certified lower bound, the least a surviving cell allows.

    (Up to this version the oracle tried every circle through two or three drone-to-slot moves,
    O(n^6) candidates: 0.7-2.4 s at n = 8, minutes at 16; the branch and bound gives the same
    values, tested against an exhaustive search over assignments.)"""
    n = len(p)
    diff = p[:, None, :] - q[None, :, :]  # (n, n, 2): drone i to slot j
    best, cols, shift = _local_search(diff)
    # t must bring every drone within `best` of some slot: the box of those translations
    lo = (diff.min(axis=1) - best).max(axis=0)
    hi = (diff.max(axis=1) + best).min(axis=0)
    half = float(max(hi - lo)) / 2 + 1e-9
    cells = ((lo + hi) / 2)[None]
    tested = 0
    lower = None  # None: every cell dropped, exact to tol
    while len(cells):
        keep, floors = [], []
        for start in range(0, len(cells), 256):
            chunk = cells[start:start + 256]
            near2, cheap = _cell_bounds(diff[..., 0], diff[..., 1], chunk, half)
            for k in np.flatnonzero(cheap < best - tol):
                if _perfect_matching(near2[k] < (best - tol) ** 2) is not None:
                    keep.append(chunk[k])
                    floors.append(cheap[k])
        tested += len(cells)
        if not keep:
            break
        order = np.argsort(floors)
        keep, floors = np.array(keep)[order], np.array(floors)[order]
        # the best move at a few cells' centres: the lowest floors, the middle of the region left
        # and cells spread over it (the floor alone can point away from the optimum)
        middle = np.argmin(np.linalg.norm(keep - keep.mean(axis=0), axis=-1))
        picks = np.unique(np.r_[np.arange(min(4, len(keep))), middle,
                                np.linspace(0, len(keep) - 1, min(4, len(keep))).astype(int)])
        for centre in keep[picks]:
            value, assigned = _bottleneck(np.linalg.norm(diff - centre, axis=-1))
            if value < best:
                centre, radius = enclosing_circle(diff[np.arange(n), assigned])
                if radius < best:
                    best, cols, shift = radius, assigned, centre
        finished = _finish(diff, keep, half, best, tol) if len(keep) > 4 else None
        if finished is not None:  # the region left, searched exactly through its circles
            radius, centre = finished
            if centre is not None:
                best, shift = radius, centre
            lower = best
            break
        if tested + 4 * len(keep) > budget:
            lower = min(float(floors[0]), best - tol)
            break
        half /= 2
        cells = (keep[:, None, :] + half * np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]])[None]).reshape(-1, 2)
    # among the assignments within the circle, the one of the least total move
    dist = np.linalg.norm(diff - shift, axis=-1)
    allowed = dist <= best * (1 + 1e-9) + 1e-9
    rows, cols = linear_sum_assignment(np.where(allowed, dist, 1e9))
    lower = best - tol if lower is None else lower
    return float(dist[rows, cols].max()), cols, shift, max(0.0, lower)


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
                 targets: torch.Tensor | None = None, shape: str = "default", tol: float = ORACLE_TOL,
                 budget: int = ORACLE_BUDGET) -> dict[str, torch.Tensor]:
    """Centralized lower bound on forming the shape from ``positions (..., N, 2)``.

    The oracle knows every position, may translate the shape anywhere and assigns drones to slots
    so that the largest single-drone move is as small as possible (bottleneck assignment). Returns
    a dict of ``(...)`` tensors: ``distance`` (that largest move, m), ``mean_distance`` (mean move
    per drone under the same assignment), ``time`` (rest-to-rest time of the largest-time move of
    that assignment with per-axis acceleration clip ``accel_limit`` m/s² and optional
    ``speed_limit`` m/s), ``assignment`` (slot per drone, -1 for masked drones), ``lower`` (a
    certified lower bound on the optimal largest move) and ``exact`` (bool: ``distance`` is within
    ``tol`` of the optimum).

    Exactness (``_oracle_one``, a branch and bound over translations): every swarm of 8 to 64
    drones we timed came out exact (to ``tol`` = 1e-5 m, or exactly), at a median of 0.05-0.4 s
    per swarm up to n = 16 and 2-2.5 s at n = 64, at most 8 s (docs/formations.md; the exhaustive
    search it replaces took 2.4 s at n = 8 and grew as n^6). A swarm that needs more than
    ``budget`` cells stops early and is reported as an interval: ``exact`` False, ``distance`` the best move found (attained by the
    returned assignment, so an upper bound on the oracle's) and ``lower`` the certified floor; a
    comparison against the oracle should then quote ``lower`` as the bound.

    ``n`` defaults to the number of active drones of each swarm; ``shape`` picks the formation
    (``consdecaf.formations.SHAPES``); ``targets`` overrides it.
    """
    from consdecaf.formations import formation

    pos = positions.detach().double().cpu().numpy()
    batch_shape = pos.shape[:-2]
    flat = pos.reshape(-1, pos.shape[-2], 2)
    m = (np.ones(flat.shape[:2], dtype=bool) if mask is None
         else mask.detach().cpu().numpy().reshape(flat.shape[:2]).astype(bool))
    out = {k: np.zeros(len(flat)) for k in ("distance", "mean_distance", "time", "lower")}
    exact = np.zeros(len(flat), dtype=bool)
    assignment = -np.ones(flat.shape[:2], dtype=np.int64)
    for b in range(len(flat)):
        p = flat[b][m[b]]
        count = len(p) if n is None else n
        if len(p) != count:
            raise ValueError(f"n={count} but swarm {b} has {len(p)} active drones")
        q = (formation(count, spacing, dtype=torch.float64, shape=shape).numpy() if targets is None
             else targets.detach().double().cpu().numpy())
        radius, cols, shift, lower = _oracle_one(p, q, tol, budget)
        moves = q[cols] + shift - p
        dist = np.linalg.norm(moves, axis=-1)
        direction = moves / np.maximum(dist[:, None], 1e-12)
        out["distance"][b] = radius
        out["lower"][b] = lower
        exact[b] = radius - lower <= tol * (1 + 1e-9)
        out["mean_distance"][b] = dist.mean()
        out["time"][b] = _move_time(dist, direction, accel_limit, speed_limit).max()
        assignment[b, np.flatnonzero(m[b])] = cols
    result = {k: torch.from_numpy(v.reshape(batch_shape)).to(positions.dtype) for k, v in out.items()}
    result["exact"] = torch.from_numpy(exact.reshape(batch_shape))
    result["assignment"] = torch.from_numpy(assignment.reshape(*batch_shape, -1))
    return result
