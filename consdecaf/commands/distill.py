"""``consdecaf distill``: one student policy from one teacher per swarm size (paper Sec. III-B)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("distill", help="distil teachers for n = 5..8 into one student policy")
    p.add_argument("teachers", nargs="*", metavar="POLICY",
                   help="teacher policy files; each one's swarm size is read from the file. \"classical\" (with "
                        "options, e.g. classical:kp=1.5) teaches every size of --sizes; it needs --student")
    p.add_argument("--teacher", action="append", default=[], metavar="N=POLICY",
                   help="teacher for swarm size N (repeatable; overrides the size read from a file)")
    p.add_argument("--sizes", default="5,6,7,8", help="swarm sizes the student must cover (default 5,6,7,8)")
    p.add_argument("--steps-per-teacher", type=int, default=60_000, help="<z,u,h> tuples per teacher (paper: 60,000)")
    p.add_argument("--iterations", type=int, default=3000, help="optimisation steps (default 3000)")
    p.add_argument("--lr", type=float, default=2e-4, help="Adam learning rate (paper: 2e-4)")
    p.add_argument("--batch", type=int, default=500, help="tuples per batch (paper: 500)")
    p.add_argument("--h-coef", type=float, default=1.0, help="weight of the attention-output term")
    p.add_argument("--message-coef", type=float, default=0.0,
                   help="weight of a term on the learned part of the next message, so the student speaks "
                        "its teachers' code (default 0: eq. 17 only; not in the paper)")
    p.add_argument("--dropout-steps", type=int, default=0,
                   help="also collect this many tuples on the drop-out schedule (8 -> 5), each step flown and "
                        "labelled by the teacher of the current swarm size (default 0: the paper's replay only)")
    p.add_argument("--dropout-interval", type=int, default=100, help="steps between drop-outs in that replay")
    p.add_argument("--dagger-rounds", type=int, default=0,
                   help="DAgger rounds after training: the student flies every replay's setting, the teacher of the "
                        "current size labels what it reaches, training goes on (default 0: teachers' flights only)")
    p.add_argument("--dagger-steps", type=int, default=30_000, help="tuples added to each replay per DAgger round")
    p.add_argument("--dagger-iterations", type=int, default=5_000, help="optimisation steps after each DAgger round")
    p.add_argument("--num-envs", type=int, default=64, help="parallel episodes while collecting")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-episodes", type=int, default=50,
                   help="after training, evaluate student and teachers per n on this many episodes (0 = skip)")
    p.add_argument("--student", default="", metavar="ALGO",
                   help="the student's network (default: its teachers'; e.g. mappo_relay under the classical controller)")
    p.add_argument("--student-config", default=None, metavar="PRESET",
                   help="training preset (TOML) whose [model] table sizes the --student network")
    p.add_argument("--out", default="runs/distill/student.pt", help="student policy file to write")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    import json
    import shlex
    import sys

    from consdecaf.cli import CliError
    from consdecaf.policy import PolicyError, load_policy
    from training.distill import DistillConfig, DistillError, compare_per_size, distill

    try:
        sizes = tuple(int(s) for s in args.sizes.split(",") if s.strip())
    except ValueError:
        raise CliError(f"--sizes must be comma-separated integers, got {args.sizes!r}") from None
    from consdecaf.controllers import is_classical

    teachers: dict[int, str] = {}
    for path in args.teachers:
        if is_classical(path):
            for n in sizes:
                if n in teachers:
                    raise CliError(f"two teachers for n={n}: {teachers[n]} and {path}")
                teachers[n] = path
            continue
        try:
            lo, hi = load_policy(path).env_config.get("agents", (None, None))
        except PolicyError as exc:
            raise CliError(str(exc)) from None
        if lo != hi:
            raise CliError(f"{path}: teacher was trained on {lo}..{hi} agents; give it as --teacher N={path}")
        if int(lo) in teachers:
            raise CliError(f"two teachers for n={lo}: {teachers[int(lo)]} and {path}")
        teachers[int(lo)] = path
    for item in args.teacher:
        n, sep, path = item.partition("=")
        if not sep or not n.strip().isdigit():
            raise CliError(f"--teacher must look like N=POLICY, got {item!r}")
        teachers[int(n)] = path
    student_model = {}
    if args.student_config is not None:
        from training.config import ConfigError, load_toml

        if not args.student:
            raise CliError("--student-config sizes the --student network: name it too")
        try:
            student_model = dict(load_toml(args.student_config).get("model", {}))
        except ConfigError as exc:
            raise CliError(str(exc)) from None
    cfg = DistillConfig(teachers=teachers, student_algo=args.student, student_model=student_model, sizes=sizes, steps_per_teacher=args.steps_per_teacher,
                        num_envs=args.num_envs, lr=args.lr, batch=args.batch, iterations=args.iterations,
                        h_coef=args.h_coef, m_coef=args.message_coef, seed=args.seed, dropout_steps=args.dropout_steps,
                        dropout_interval=args.dropout_interval, dagger_rounds=args.dagger_rounds,
                        dagger_steps=args.dagger_steps, dagger_iterations=args.dagger_iterations)
    command = "consdecaf " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    try:
        result = distill(cfg, args.out, progress_bar=not args.json, command=command)
    except DistillError as exc:
        raise CliError(str(exc)) from None
    if args.eval_episodes:
        result["per_size"] = compare_per_size(args.out, teachers, args.eval_episodes)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"student written to {result['out']} (collect {result['collect_s']} s, train {result['train_s']} s)")
    print(f"loss: first 100 iterations {result['loss_first_100']:.4f} -> last 100 {result['loss_last_100']:.4f}")
    if "per_size" in result:
        print(f"{'n':>3} {'teacher success':>16} {'student success':>16} {'kept':>6} {'teacher coll.':>14} {'student coll.':>14}")
        for r in result["per_size"]:
            print(f"{r['n']:>3} {r['teacher_success']:>16.2f} {r['student_success']:>16.2f} {r['kept']:>6.2f} "
                  f"{r['teacher_collisions']:>14.2f} {r['student_collisions']:>14.2f}")
    return 0
