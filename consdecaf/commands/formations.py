"""``consdecaf formations``: list the target shapes and optionally plot them."""

from __future__ import annotations


def register(sub) -> None:
    parser = sub.add_parser("formations", help="show the target formation shapes (and plot them)")
    parser.add_argument("--plot", metavar="PATH", help="write a picture of the shapes (e.g. out.png)")
    parser.add_argument("--sizes", default="5,6,7,8", help="comma-separated swarm sizes (default 5,6,7,8)")
    parser.add_argument("--spacing", type=float, default=1.0, help="nearest-slot spacing in metres")
    parser.set_defaults(func=run)


def run(args) -> int:
    from consdecaf.cli import CliError
    from consdecaf.formations import formation, plot_formations, shape_name

    try:
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
        shapes = {n: formation(n, args.spacing) for n in sizes}
    except ValueError as exc:
        raise CliError(str(exc)) from None
    for n, pts in shapes.items():
        coords = "  ".join(f"({x:+.2f},{y:+.2f})" for x, y in pts.tolist())
        print(f"n={n} {shape_name(n):10s} {coords}")
    if args.plot:
        plot_formations(args.plot, sizes, args.spacing)
        print(f"wrote {args.plot}")
    return 0
