"""``consdecaf train``: train a formation policy with MAPPO (flags derived from ``TrainConfig``)."""

from __future__ import annotations

import shlex
import sys

from consdecaf.cli import CliError


def register(sub) -> None:
    from training.config import add_config_arguments  # light: dataclasses only, no torch work

    parser = sub.add_parser("train", help="train a ConsMAC / baseline policy with MAPPO",
                            description="Train a formation policy. Every field of training.config.TrainConfig "
                                        "(and its [env] and [model] tables) is a flag; --config FILE.toml sets "
                                        "them from a file, flags override the file.")
    parser.add_argument("--config", metavar="FILE.toml", help="TOML file with config fields ([env], [model] tables)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its checkpoint.pt (config from the checkpoint; "
                             "--updates / --time-budget-s may extend it)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(parser)
    parser.set_defaults(func=_run)


def _run(args) -> int:
    from training.config import ConfigError, config_from_args
    from training.train import ResumeError, train

    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    command = "consdecaf " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else ""
    try:
        given = tuple(name for name in ("updates", "time_budget_s") if getattr(args, f"cfg__{name}", None) is not None)
        result = train(cfg, resume=args.resume, progress_bar=not args.no_progress, command=command, extend=given)
    except (ResumeError, ValueError) as exc:
        raise CliError(str(exc)) from None
    if "success_rate" in result:
        print(f"best evaluation (update {result.get('update')}): success {result['success_rate']:.2f}, "
              f"return {result['return']:.1f}, collisions {result['collisions']:.2f}; policy: {cfg.out}/policy.pt")
    return 0
