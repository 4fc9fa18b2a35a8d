"""``consdecaf plot curves RUN_DIR...``: learning curves, mean and spread over seeds, as PNG;
``consdecaf plot summary RUN_DIR...``: what a results table reads off the runs' metrics.csv."""

from __future__ import annotations

from consdecaf.cli import CliError


def register(sub) -> None:
    parser = sub.add_parser("plot", help="plots of training runs")
    what = parser.add_subparsers(dest="plot", metavar="WHAT", required=True)
    curves = what.add_parser("curves", help="learning curves of run directories (metrics.csv), grouped by label")
    curves.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories written by `consdecaf train`")
    curves.add_argument("--out", default="curves.png", help="output PNG (default curves.png)")
    curves.add_argument("--metric", default="eval_success",
                        help="metrics.csv column to plot (default eval_success; e.g. return, success, eval_return)")
    curves.add_argument("--x", default="wall_s", choices=("wall_s", "update", "agent_steps"), help="x axis (default wall_s)")
    curves.add_argument("--label", default="algo",
                        help="group runs by this config field, or several joined by commas (e.g. algo,local_reward); default algo; runs of one group are seeds")
    curves.add_argument("--title", default=None, help="figure title")
    curves.set_defaults(func=_run)
    summary = what.add_parser("summary", help="a markdown table per run: updates, wall clock, first evaluation at a success threshold, last evaluation")
    summary.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories written by `consdecaf train`")
    summary.add_argument("--threshold", type=float, default=0.9, help="evaluation success to report the first hit of (default 0.9)")
    summary.set_defaults(func=_summary)


def _run(args) -> int:
    from training.plots import PlotError, plot_curves

    try:
        groups = plot_curves(args.runs, args.out, metric=args.metric, x=args.x, label=args.label, title=args.title)
    except PlotError as exc:
        raise CliError(str(exc)) from None
    print(f"wrote {args.out}: " + ", ".join(f"{k} ({n} runs)" for k, n in groups.items()))
    return 0


def _summary(args) -> int:
    from training.plots import PlotError, summary_table

    if not 0.0 <= args.threshold <= 1.0:
        raise CliError(f"--threshold must be a success rate between 0 and 1, got {args.threshold}")
    try:
        print(summary_table(args.runs, args.threshold))
    except PlotError as exc:
        raise CliError(str(exc)) from None
    return 0
