"""``lerobot-safety reproduce <study>``: a registered case study end to end."""

from __future__ import annotations

import argparse


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from lerobot_safety.registry import get_study

    if args.study == "all":
        from lerobot_safety.reproduce.suite import reproduce_all

        index = reproduce_all(args.out or "outputs/reproduce", profile=args.profile, seed=args.seed,
                              device=args.device, jobs=args.jobs)
        print(f"report index: {index}")
        return 0
    spec = get_study(args.study)
    if args.profile not in spec.profiles:
        raise ValueError(f"study {args.study!r} has no profile {args.profile!r}; profiles: {', '.join(spec.profiles)}")
    out = args.out or f"outputs/reproduce/{args.study}"
    report = spec.build(out, profile=args.profile, seed=args.seed, device=args.device, jobs=args.jobs).run()
    print(f"report: {report}")
    return 0


def add_parsers(sub) -> None:
    import lerobot_safety.reproduce.studies  # noqa: F401  (the built-in studies register at import)
    from lerobot_safety.registry import STUDIES

    studies = {n: STUDIES.get(n) for n in STUDIES}
    rep = sub.add_parser("reproduce", help="reproduce a case study end to end (resumable) with a report",
                         epilog="registered studies: " + "; ".join(f"{n}: {s.description}" for n, s in studies.items()))
    rep.add_argument("study", choices=[*studies, "all"],
                     help="a registered study, or all: every study on one stage graph, with OUT/index.md")
    rep.add_argument("--profile", default="cpu",
                     help="cpu: <= 15 min on 2 cores; paper: the method's sizes (GPU); tiny: a smoke test "
                          "(the study's profiles: " + "; ".join(f"{n}: {', '.join(s.profiles)}" for n, s in studies.items())
                          + ")")
    rep.add_argument("--out", default=None, help="study folder (default outputs/reproduce/<study>); for all: the folder holding "
                                                       "one folder per study (default outputs/reproduce)")
    rep.add_argument("--seed", type=int, default=0)
    rep.add_argument("--device", default=None, help="default: cuda when available, else cpu")
    rep.add_argument("--jobs", type=int, default=None,
                     help="trainings run at once (default: 2 on a CPU with >= 2 cores, 1 on CUDA); results do not "
                          "depend on it")
    rep.set_defaults(func=_cmd_reproduce)
