"""``lerobot-safety`` command line: record, summarize and push safety datasets.

Training and evaluation use the stock ``lerobot-train`` / ``lerobot-eval`` (our policy and env types are
LeRobot plugins); this command covers what LeRobot has no command for.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys


def _cmd_record(args: argparse.Namespace) -> int:
    from lerobot_safety.data.recording import format_summary, record_dataset, summarize_dataset

    try:
        root = record_dataset(
            env=args.env, episodes=args.episodes, root=args.root, seed=args.seed, repo_id=args.repo_id,
            image_size=args.image_size, max_steps=args.max_steps, policy=args.policy,
            overwrite=args.overwrite, resume=args.resume, use_videos=args.video,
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lerobot-safety", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    rec = sub.add_parser("record", help="record a safety dataset from a simulated env")
    rec.add_argument("--env", default="thermal_unicycle")
    rec.add_argument("--episodes", type=int, required=True)
    rec.add_argument("--root", required=True, help="dataset folder to create")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--repo-id", default=None, help="Hub id recorded in the metadata (default local/<root name>)")
    rec.add_argument("--image-size", type=int, default=128)
    rec.add_argument("--max-steps", type=int, default=100)
    rec.add_argument("--policy", default="random", choices=["random", "goal", "stay"],
                     help="random controls (paper data) or the scripted teleop-like demonstrator")
    group = rec.add_mutually_exclusive_group()
    group.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --root")
    group.add_argument("--resume", action="store_true", help="append episodes until --episodes are recorded")
    rec.add_argument("--video", action="store_true", help="store images as videos (default: lossless PNG frames)")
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
    return parser


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    # LeRobot probes torchcodec at import and logs a long ffmpeg traceback when the system has no ffmpeg
    # libraries; our datasets store lossless PNG frames by default and decode videos with pyav otherwise.
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileExistsError, FileNotFoundError, PermissionError, ConnectionError) as err:
        print(f"lerobot-safety {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
