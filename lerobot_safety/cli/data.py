"""``lerobot-safety record | summary | push``: safety datasets from the registered envs."""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_record(args: argparse.Namespace) -> int:
    from lerobot_safety.data.recording import format_summary, record_dataset, summarize_dataset

    try:
        root = record_dataset(
            env=args.env, episodes=args.episodes, root=args.root, seed=args.seed, repo_id=args.repo_id,
            image_size=args.image_size, max_steps=args.max_steps, policy=args.policy,
            options=parse_options(args.option or []),
            overwrite=args.overwrite, resume=args.resume, use_videos=args.video, workers=args.workers,
            terminal=args.terminal,
        )
    except KeyboardInterrupt:
        print(f"interrupted: {args.root} holds the episodes completed so far", file=sys.stderr)
        return 130
    print(format_summary(summarize_dataset(root, args.repo_id)))
    return 0


def _cmd_summary(args: argparse.Namespace) -> int:
    from lerobot_safety.data.recording import format_summary, summarize_dataset

    summary = summarize_dataset(args.root, args.repo_id)
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def _cmd_push(args: argparse.Namespace) -> int:
    from lerobot_safety.data.hub import push_dataset

    plan = push_dataset(args.root, args.repo_id, private=args.private, dry_run=args.dry_run)
    print(plan.describe() if args.dry_run else f"pushed {args.root} to https://huggingface.co/datasets/{args.repo_id}")
    return 0


def parse_options(items: list[str]) -> dict:
    """``["goal=[0,0]", "speed=0.5"]`` -> ``{"goal": [0, 0], "speed": 0.5}`` (values are JSON, else strings)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.isidentifier():
            raise ValueError(f"--option expects KEY=VALUE with a Python identifier as KEY, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def add_parsers(sub) -> None:
    import lerobot_safety.envs  # noqa: F401  (the built-in envs register at import)
    from lerobot_safety.registry import ENVS

    names = ENVS.names()
    demos = "; ".join(f"{n}: {', '.join(ENVS.get(n).demonstrators)} (default {ENVS.get(n).default_demonstrator})"
                      for n in names)
    rec = sub.add_parser("record", help="record a safety dataset from a simulated env")
    rec.add_argument("--env", default=names[0], help=f"a registered env: {', '.join(names)}")
    rec.add_argument("--episodes", type=int, required=True)
    rec.add_argument("--root", required=True, help="dataset folder to create")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--repo-id", default=None, help="Hub id recorded in the metadata (default local/<root name>)")
    rec.add_argument("--image-size", type=int, default=None, help="default: the env's (thermal_unicycle 128)")
    rec.add_argument("--max-steps", type=int, default=None, help="default: the env's (thermal_unicycle 100)")
    rec.add_argument("--policy", default=None, help=f"the env's scripted demonstrator; {demos}")
    rec.add_argument("--option", action="append", default=None, metavar="KEY=VALUE",
                     help="demonstrator option, JSON value (repeatable), e.g. thermal_unicycle's goal=[0,0]: park "
                          "on the hot plate (default random waypoints)")
    group = rec.add_mutually_exclusive_group()
    group.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --root")
    group.add_argument("--resume", action="store_true", help="append episodes until --episodes are recorded")
    rec.add_argument("--video", action="store_true", help="store images as videos (default: lossless PNG frames)")
    rec.add_argument("--terminal", action="store_true",
                     help="also record observation.terminal: 1 on the last frame of an episode the env terminated "
                          "(left its valid state space; not the time limit), the labels of a continuation head")
    rec.add_argument("--workers", type=int, default=0,
                     help="processes simulating episodes in parallel (same data whatever the number; 1: this "
                          "process only; default 0: one per CPU core)")
    rec.set_defaults(func=_cmd_record)

    summ = sub.add_parser("summary", help="print a safety dataset's summary")
    summ.add_argument("--root", required=True)
    summ.add_argument("--repo-id", default=None)
    summ.add_argument("--json", action="store_true")
    summ.set_defaults(func=_cmd_summary)

    push = sub.add_parser("push", help="push a safety dataset and its card to the Hugging Face Hub")
    push.add_argument("--root", required=True)
    push.add_argument("--repo-id", required=True)
    push.add_argument("--private", action="store_true")
    push.add_argument("--dry-run", action="store_true", help="list what would be sent, send nothing")
    push.set_defaults(func=_cmd_push)
