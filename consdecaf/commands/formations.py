"""``consdecaf formations``: list the target shapes and optionally plot them."""

from __future__ import annotations


def register(sub) -> None:
    parser = sub.add_parser("formations", help="show the target formation shapes (and plot them)")
    parser.add_argument("--plot", metavar="PATH", help="write a picture of the shapes (e.g. out.png)")
    parser.add_argument("--sizes", default="5,6,7,8", help="comma-separated swarm sizes, 2 to 64 (default 5,6,7,8)")
    parser.add_argument("--shape", default="default", metavar="SHAPE[,SHAPE...]",
                        help="comma-separated shapes, one row each in the plot: default (5-8 named, a ring "
                             "otherwise), ring/circle, grid, wedge, line (default: default)")
    parser.add_argument("--spacing", type=float, default=1.0, help="nearest-slot spacing in metres")
    parser.set_defaults(func=run)


def run(args) -> int:
    from consdecaf.cli import CliError
    from consdecaf.formations import formation, plot_formations, shape_name

    try:
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
        shapes = [s.strip() for s in args.shape.split(",") if s.strip()]
        if not sizes or not shapes:
            raise ValueError("--sizes and --shape need at least one value each")
        table = {(shape, n): formation(n, args.spacing, shape=shape) for shape in shapes for n in sizes}
    except ValueError as exc:
        raise CliError(str(exc)) from None
    for (shape, n), pts in table.items():
        coords = "  ".join(f"({x:+.2f},{y:+.2f})" for x, y in pts.tolist())
        print(f"n={n} {shape_name(n, shape):10s} {coords}")
    if args.plot:
        plot_formations(args.plot, sizes, args.spacing, shapes)
        print(f"wrote {args.plot}")
    return 0
