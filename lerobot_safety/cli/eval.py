"""``lerobot-safety eval``: closed-loop trials of a pretrained policy (shield, hj_filter, nominal).

Usage::

    lerobot-safety eval --policy.path=outputs/train/hj_rgb_mm/checkpoints/last/pretrained_model \
        --env.type=thermal_unicycle --env.image_size=32 --episodes 20 --batch-size 4 --seed 0 \
        --out outputs/eval/hj_rgb_mm

    # several policies on the same seeds, one comparison table:
    lerobot-safety eval --compare rgb=PATH_A --compare rgb_mm=PATH_B --env.type=thermal_unicycle ... --out DIR

Environment options are LeRobot's (``--env.type=... --env.<field>=...``, parsed by draccus with
:func:`lerobot_safety.cli.common.parse_env_config`). The rollout is LeRobot's own (``lerobot_eval.rollout``); the
report (JSON + Markdown + plots) is described in :mod:`lerobot_safety.evaluation`.

``add_parsers(subparsers)`` registers the sub-command on ``lerobot-safety``'s parser.
"""

from __future__ import annotations

import argparse

from lerobot_safety.cli.common import parse_env_config


def _parse_compare(items: list[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--compare expects NAME=PATH, got {item!r}")
        if name in out:
            raise ValueError(f"--compare name {name!r} given twice")
        out[name] = path
    return out


def _cmd_eval(args: argparse.Namespace) -> int:
    import lerobot_safety.policies  # noqa: F401  (registers our policy types)
    from lerobot_safety.evaluation import compare_policies, evaluate_policy, format_report_markdown

    env_cfg = parse_env_config(getattr(args, "env_args", []) or [])
    path = getattr(args, "policy.path")
    compare = _parse_compare(args.compare or [])
    if bool(path) == bool(compare):
        raise ValueError("pass either --policy.path=PATH or one or more --compare NAME=PATH")
    if compare:
        result = compare_policies(compare, env_cfg, args.episodes, args.batch_size, args.seed, args.out,
                                  args.device, progress=not args.no_progress)
        print(result.get("markdown", ""))
        print(f"comparison written to {args.out}")
        return 0
    report = evaluate_policy(path, env_cfg, args.episodes, args.batch_size, args.seed, args.out, args.device,
                             progress=not args.no_progress)
    print(format_report_markdown(report))
    print(f"report written to {args.out}/report.json and report.md")
    return 0


def add_parsers(subparsers) -> argparse.ArgumentParser:
    """Register ``eval`` on ``lerobot-safety``'s sub-parsers (``--env.*`` arguments arrive as ``args.env_args``)."""
    ev = subparsers.add_parser(
        "eval", help="closed-loop trials with violation/intervention/success/escape rates (Wilson intervals)",
        epilog="Environment options are LeRobot's: --env.type=<registered env> --env.<field>=...",
    )
    ev.add_argument("--policy.path", default=None, help="a pretrained policy folder (shield, hj_filter, nominal)")
    ev.add_argument("--compare", action="append", default=None, metavar="NAME=PATH",
                    help="evaluate several policies on the same seeds (repeatable) instead of --policy.path")
    ev.add_argument("--episodes", type=int, required=True)
    ev.add_argument("--batch-size", type=int, default=1, help="parallel envs per LeRobot rollout")
    ev.add_argument("--seed", type=int, default=0, help="episode i uses seed + i")
    ev.add_argument("--device", default="cpu")
    ev.add_argument("--out", required=True, help="report folder")
    ev.add_argument("--no-progress", action="store_true")
    ev.set_defaults(func=_cmd_eval)
    return ev
