"""Target formation shapes: ``formation(n, shape=...)`` gives ``(n, 2)`` positions in metres,
centred at the origin (centroid at (0, 0)), for any ``n`` from 2 up.

The paper's Fig. 1 shapes are not part of its text, so these shapes are our choice. The swarm
travels north (+y, towards the default destination (0, 10) m). Every shape is cut from a
triangular or square lattice whose nearest slots are ``spacing`` apart (default 1 m), or is a ring
whose neighbouring slots are ``spacing`` apart, so no two slots are closer than ``spacing``.

``shape="default"`` is the table every shipped policy was trained on (front = north):

====  ========================================================================================
n     shape
====  ========================================================================================
5     wedge: a V, apex in front, two slots on each arm
6     triangle: rows of 1, 2 and 3 slots from front to back
7     hexagon around a centre slot (flat sides north and south)
8     arrowhead: a V with three slots on each arm and one slot inside, behind the apex
====  ========================================================================================

and any other ``n >= 2`` a ring. The other shapes (``SHAPES``) follow one rule for every n:

* ``ring`` (alias ``circle``): a regular n-gon whose neighbouring slots are ``spacing`` apart,
  its first slot pointing north (radius 2.6 m at n = 16, 10.2 m at 64);
* ``grid``: a near-square block of the square lattice, ``ceil(sqrt(n))`` columns, filled row by
  row from the front, the last (back) row centred;
* ``wedge``: a V on the triangular lattice, apex in front; an even n has a tip of two slots side
  by side (n = 5 is the default table's wedge);
* ``line``: a line abreast, perpendicular to the travel.

``consdecaf formations --shape grid --sizes 16,32,64 --plot out.png`` draws them.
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

SHAPE_NAMES = {5: "wedge", 6: "triangle", 7: "hexagon", 8: "arrowhead"}  #: the default table's

#: every ``shape`` a formation may take (``EnvConfig.shape``, ``--shape``); "circle" is "ring"
SHAPES = ("default", "ring", "circle", "grid", "wedge", "line")


def check_shape(shape: str) -> str:
    """``shape`` if it is one of ``SHAPES``, else ValueError naming them."""
    if shape not in SHAPES:
        raise ValueError(f"unknown formation shape {shape!r}; use one of {', '.join(SHAPES)}")
    return shape


def shape_name(n: int, shape: str = "default") -> str:
    """Human-readable name of the shape used for ``n`` drones."""
    if check_shape(shape) == "default":
        return SHAPE_NAMES.get(n, f"{n}-ring")
    return f"{n}-{'ring' if shape == 'circle' else shape}"


def _ring(n: int) -> list[tuple[float, float]]:
    radius = 1.0 / (2.0 * math.sin(math.pi / n))  # neighbouring slots one spacing apart
    return [(radius * math.sin(2 * math.pi * k / n), radius * math.cos(2 * math.pi * k / n))
            for k in range(n)]


def _grid(n: int) -> list[tuple[float, float]]:
    cols = math.ceil(math.sqrt(n))
    points = []
    for row in range(math.ceil(n / cols)):
        width = min(cols, n - row * cols)  # the back row may be short: centred
        points += [(k - (width - 1) / 2, -float(row)) for k in range(width)]
    return points


def _wedge(n: int) -> list[tuple[float, float]]:
    tip = 0.0 if n % 2 else 0.5  # odd n: one apex slot; even n: two slots side by side
    points = [(0.0, 0.0)] if n % 2 else [(-0.5, 0.0), (0.5, 0.0)]
    for k in range(1, (n - 1) // 2 + 1):
        points += [(-(tip + k / 2), -k * _H), (tip + k / 2, -k * _H)]
    return points


def _line(n: int) -> list[tuple[float, float]]:
    return [(k - (n - 1) / 2, 0.0) for k in range(n)]


_RULES = {"ring": _ring, "circle": _ring, "grid": _grid, "wedge": _wedge, "line": _line}


def formation(n: int, spacing: float = 1.0, dtype: torch.dtype = torch.float32,
              device: torch.device | str | None = None, shape: str = "default") -> torch.Tensor:
    """Target shape for ``n`` drones: ``(n, 2)`` tensor (x east, y north), centroid at the origin."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise ValueError(f"n must be an integer >= 2 (a formation needs two drones), got {n!r}")
    if not (isinstance(spacing, (int, float)) and math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be a positive finite number of metres, got {spacing!r}")
    rule = _RULES.get(check_shape(shape))
    points = torch.tensor(rule(n) if rule else (_SHAPES.get(n) or _ring(n)), dtype=torch.float64)
    points = (points - points.mean(dim=0)) * spacing
    return points.to(dtype=dtype, device=device)


def formation_radius(n: int, spacing: float = 1.0, shape: str = "default") -> float:
    """Distance (m) from the centroid to the farthest slot of ``formation(n)``."""
    return float(formation(n, spacing, dtype=torch.float64, shape=shape).norm(dim=-1).max())


def formation_table(n_max: int, spacing: float = 1.0, dtype: torch.dtype = torch.float32,
                    device: torch.device | str | None = None, shape: str = "default"
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Every shape up to ``n_max`` padded into one table, for batched lookup by active count.

    Returns ``(targets, valid)``: ``targets[n]`` is ``(n_max, 2)`` with ``formation(n)`` in its
    first ``n`` rows and zeros after; ``valid[n]`` marks those rows. Rows 0 and 1 are empty.
    """
    if n_max < 2:
        raise ValueError(f"n_max must be >= 2, got {n_max}")
    targets = torch.zeros(n_max + 1, n_max, 2, dtype=dtype, device=device)
    valid = torch.zeros(n_max + 1, n_max, dtype=torch.bool, device=device)
    for n in range(2, n_max + 1):
        targets[n, :n] = formation(n, spacing, dtype=dtype, device=device, shape=shape)
        valid[n, :n] = True
    return targets, valid


def plot_formations(path: str, sizes=(5, 6, 7, 8), spacing: float = 1.0, shapes=("default",)) -> None:
    """Draw the shapes for ``sizes`` (columns) and ``shapes`` (rows) into an image file (PNG, SVG,
    ...); each panel is scaled to its shape, slots numbered where they are few enough to read."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, cols = len(shapes), len(sizes)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.4 * rows), squeeze=False)
    for r, shape in enumerate(shapes):
        for ax, n in zip(axes[r], sizes):
            pts = formation(n, spacing, shape=shape).numpy()
            reach = max(2.2 * spacing, float(abs(pts).max()) + 0.8 * spacing)
            big = n > 20
            ax.scatter(pts[:, 0], pts[:, 1], s=(30 if big else 160), color="tab:blue", zorder=3)
            if not big:
                for k, (x, y) in enumerate(pts):
                    ax.annotate(str(k), (x, y), ha="center", va="center", color="white", fontsize=8, zorder=4)
            ax.set_title(f"n = {n}: {shape_name(n, shape)}")
            ax.set_aspect("equal")
            ax.set_xlim(-reach, reach)
            ax.set_ylim(-reach, reach)
            ax.grid(True, alpha=0.3)
            ax.set_xlabel("x east (m)")
        axes[r][0].set_ylabel("y north (m)  → travel")
    fig.suptitle(f"Cons-DecAF target formations (spacing {spacing:g} m, centroid at origin)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
