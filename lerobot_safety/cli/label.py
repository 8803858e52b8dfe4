"""``lerobot-safety label``: add safety labels, from a rule over a recorded stream, to a new dataset."""

from __future__ import annotations

import argparse


def parse_roi(text: str) -> tuple[float, ...]:
    """``"0.3,0.3,0.7,0.7"`` -> ``(0.3, 0.3, 0.7, 0.7)`` (checked by :class:`ImageRule`)."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--roi expects 4 comma-separated fractions x0,y0,x1,y1, got {text!r}") from None
    if len(values) != 4:
        raise ValueError(f"--roi expects 4 comma-separated fractions x0,y0,x1,y1, got {text!r}")
    return values


def rule_from_args(args: argparse.Namespace):
    """The env's own rule (``--env``) or one given by ``--key --roi --threshold [--channel] [--statistic]``."""
    from lerobot_safety.data.labelling import ImageRule

    custom = {"--key": args.key, "--roi": args.roi, "--threshold": args.threshold}
    if args.env is not None:
        given = [k for k, v in custom.items() if v is not None]
        if given or args.channel is not None or args.statistic is not None or args.quantity is not None:
            raise ValueError("--env uses the env's own rule: give either --env or --key/--roi/--threshold")
        import lerobot_safety.envs  # noqa: F401  (the built-in envs register at import)
        from lerobot_safety.registry import get_env

        spec = get_env(args.env)
        if spec.safety.image_rule is None:
            raise ValueError(f"env {args.env!r} has no image rule to label recorded data with; give "
                             "--key/--roi/--threshold")
        return spec.safety.image_rule
    missing = [k for k, v in custom.items() if v is None]
    if missing:
        raise ValueError(f"give --env NAME or a rule: missing {', '.join(missing)}")
    return ImageRule(key=args.key, roi=parse_roi(args.roi), threshold=args.threshold, channel=args.channel,
                     statistic=args.statistic or "mean", quantity=args.quantity or "roi_intensity")


def _cmd_label(args: argparse.Namespace) -> int:
    from lerobot_safety.data.labelling import label_dataset
    from lerobot_safety.data.recording import format_summary, summarize_dataset

    rule = rule_from_args(args)
    print(rule.describe())
    out = label_dataset(args.source, args.out, rule, source_repo_id=args.source_repo_id, repo_id=args.repo_id,
                        overwrite=args.overwrite)
    print(format_summary(summarize_dataset(out, args.repo_id)))
    return 0


def add_parsers(sub) -> None:
    import lerobot_safety.envs  # noqa: F401
    from lerobot_safety.data.labelling import STATISTICS
    from lerobot_safety.registry import ENVS

    envs = [n for n in ENVS.names() if ENVS.get(n).safety.image_rule is not None]
    p = sub.add_parser(
        "label", help="write a new dataset with observation.failure from a rule over a recorded image stream",
        description="Reads --source (never modified) and writes --out with every source feature, frame, episode, "
                    "task and fps plus observation.failure and the rule's quantity (observation.environment_state)."
                    " Images are stored as lossless PNG frames; video sources are decoded and stored as PNG frames.")
    p.add_argument("--source", required=True, help="the recorded LeRobot dataset folder (read only)")
    p.add_argument("--source-repo-id", default=None, help="its repo id (default local/<source name>)")
    p.add_argument("--out", required=True, help="the new dataset folder")
    p.add_argument("--repo-id", default=None, help="repo id of the new dataset (default local/<out name>)")
    p.add_argument("--env", default=None, help=f"use a registered env's own rule: {', '.join(envs) or 'none'}")
    p.add_argument("--key", default=None, help="image feature the rule reads, e.g. observation.images.ir")
    p.add_argument("--roi", default=None, metavar="X0,Y0,X1,Y1",
                   help="region of interest as fractions of the image width / height, e.g. 0.3,0.3,0.7,0.7")
    p.add_argument("--threshold", type=float, default=None, help="unsafe iff the statistic / 255 exceeds this")
    p.add_argument("--channel", type=int, default=None, help="channel the rule reads (default: grey, the mean)")
    p.add_argument("--statistic", choices=STATISTICS, default=None, help="over the ROI (default mean)")
    p.add_argument("--quantity", default=None,
                   help="name of the statistic in observation.environment_state (default roi_intensity)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    p.set_defaults(func=_cmd_label)
