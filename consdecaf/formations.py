"""Target formation shapes: ``formation(n)`` gives ``(n, 2)`` positions in metres, centred at the origin.

The paper's Fig. 1 shapes are not part of its text, so these shapes are our choice. The swarm
travels north (+y, towards the default destination (0, 10) m). Every shape is cut from a
triangular lattice whose nearest slots are ``spacing`` apart (default 1 m), so no two slots are
closer than ``spacing``:

====  ========================================================================================
n     shape (front = north)
====  ========================================================================================
5     wedge: a V, apex in front, two slots on each arm
6     triangle: rows of 1, 2 and 3 slots from front to back
7     hexagon around a centre slot (flat sides north and south)
8     arrowhead: a V with three slots on each arm and one slot inside, behind the apex
====  ========================================================================================

Any other ``n >= 2`` follows the general rule: a ring (regular n-gon) whose neighbouring slots
are ``spacing`` apart, its first slot pointing north. ``consdecaf formations --plot out.png``
draws them all.
"""

from __future__ import annotations

import math

import torch

_H = math.sqrt(3.0) / 2.0  # row pitch of the triangular lattice, in units of the spacing

# Lattice coordinates (x east, y north) in units of the spacing, before centring.
_SHAPES: dict[int, list[tuple[float, float]]] = {
    5: [(0.0, 0.0), (-0.5, -_H), (0.5, -_H), (-1.0, -2 * _H), (1.0, -2 * _H)],
    6: [(0.0, 0.0), (-0.5, -_H), (0.5, -_H), (-1.0, -2 * _H), (0.0, -2 * _H), (1.0, -2 * _H)],
    7: [(0.0, 0.0), (-1.0, 0.0), (1.0, 0.0), (-0.5, _H), (0.5, _H), (-0.5, -_H), (0.5, -_H)],
    8: [(0.0, 0.0), (-0.5, -_H), (0.5, -_H), (-1.0, -2 * _H), (1.0, -2 * _H),
        (-1.5, -3 * _H), (1.5, -3 * _H), (0.0, -2 * _H)],
}

SHAPE_NAMES = {5: "wedge", 6: "triangle", 7: "hexagon", 8: "arrowhead"}


def shape_name(n: int) -> str:
    """Human-readable name of the shape used for ``n`` drones."""
    return SHAPE_NAMES.get(n, f"{n}-ring")


def _ring(n: int) -> list[tuple[float, float]]:
    radius = 1.0 / (2.0 * math.sin(math.pi / n))  # neighbouring slots one spacing apart
    return [(radius * math.sin(2 * math.pi * k / n), radius * math.cos(2 * math.pi * k / n))
            for k in range(n)]


def formation(n: int, spacing: float = 1.0, dtype: torch.dtype = torch.float32,
              device: torch.device | str | None = None) -> torch.Tensor:
    """Target shape for ``n`` drones: ``(n, 2)`` tensor (x east, y north), centroid at the origin."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise ValueError(f"n must be an integer >= 2 (a formation needs two drones), got {n!r}")
    if not (isinstance(spacing, (int, float)) and math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be a positive finite number of metres, got {spacing!r}")
    points = torch.tensor(_SHAPES.get(n) or _ring(n), dtype=torch.float64)
    points = (points - points.mean(dim=0)) * spacing
    return points.to(dtype=dtype, device=device)


def formation_table(n_max: int, spacing: float = 1.0, dtype: torch.dtype = torch.float32,
                    device: torch.device | str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Every shape up to ``n_max`` padded into one table, for batched lookup by active count.

    Returns ``(targets, valid)``: ``targets[n]`` is ``(n_max, 2)`` with ``formation(n)`` in its
    first ``n`` rows and zeros after; ``valid[n]`` marks those rows. Rows 0 and 1 are empty.
    """
    if n_max < 2:
        raise ValueError(f"n_max must be >= 2, got {n_max}")
    targets = torch.zeros(n_max + 1, n_max, 2, dtype=dtype, device=device)
    valid = torch.zeros(n_max + 1, n_max, dtype=torch.bool, device=device)
    for n in range(2, n_max + 1):
        targets[n, :n] = formation(n, spacing, dtype=dtype, device=device)
        valid[n, :n] = True
    return targets, valid


def plot_formations(path: str, sizes=(5, 6, 7, 8), spacing: float = 1.0) -> None:
    """Draw the shapes for ``sizes`` side by side into an image file (PNG, SVG, ...)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(sizes), figsize=(3.2 * len(sizes), 3.4), squeeze=False)
    for ax, n in zip(axes[0], sizes):
        pts = formation(n, spacing).numpy()
        ax.scatter(pts[:, 0], pts[:, 1], s=160, color="tab:blue", zorder=3)
        for k, (x, y) in enumerate(pts):
            ax.annotate(str(k), (x, y), ha="center", va="center", color="white", fontsize=8, zorder=4)
        ax.set_title(f"n = {n}: {shape_name(n)}")
        ax.set_aspect("equal")
        ax.set_xlim(-2.2 * spacing, 2.2 * spacing)
        ax.set_ylim(-2.2 * spacing, 2.2 * spacing)
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("x east (m)")
    axes[0][0].set_ylabel("y north (m)  → travel")
    fig.suptitle(f"Cons-DecAF target formations (spacing {spacing:g} m, centroid at origin)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
