"""``lerobot-safety`` command line: datasets, shields, calibration, diagnostics, closed-loop evaluation.

Training and evaluation use the stock ``lerobot-train`` / ``lerobot-eval`` (our policy and env types are
LeRobot plugins); this command covers what LeRobot has no command for.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path


def _cmd_record(args: argparse.Namespace) -> int:
    from lerobot_safety.data.recording import format_summary, record_dataset, summarize_dataset

    try:
        root = record_dataset(
            env=args.env, episodes=args.episodes, root=args.root, seed=args.seed, repo_id=args.repo_id,
            image_size=args.image_size, max_steps=args.max_steps, policy=args.policy,
            goal=tuple(args.goal) if args.goal else None,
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


def parse_env_config(env_args: list[str]):
    """An ``EnvConfig`` from LeRobot-style ``--env.type=... --env.<field>=...`` arguments (draccus)."""
    from dataclasses import make_dataclass

    import draccus
    import lerobot_env_safety  # noqa: F401  (registers our env types)
    from lerobot.envs.configs import EnvConfig

    _Env = make_dataclass("_Env", [("env", EnvConfig)])  # real annotations for draccus
    if not any(a.startswith("--env.type") for a in env_args):
        raise ValueError("pass the environment as --env.type=<type> (e.g. --env.type=thermal_unicycle)")
    return draccus.parse(config_class=_Env, args=env_args).env


SHIELD_OPTIONS = ("mode", "fallback", "eps", "q_eps", "n_execute", "action_stride", "device")


def _cmd_shield(args: argparse.Namespace) -> int:
    import lerobot_policy_safety  # noqa: F401
    from lerobot_policy_safety.configuration_safety_shield import SafetyShieldConfig
    from lerobot_policy_safety.modeling_safety_shield import SafetyShieldPolicy

    fields = json.loads(Path(args.config).read_text()) if args.config else {}
    fields.update({k: getattr(args, k) for k in SHIELD_OPTIONS if getattr(args, k) is not None})
    fields.setdefault("device", "cpu")
    cfg = SafetyShieldConfig(**fields, nominal_path=args.nominal, world_model_path=args.world_model, hj_path=args.hj)
    SafetyShieldPolicy(cfg).save_pretrained(args.out)
    print(f"assembled a {cfg.mode} safety_shield in {args.out} (evaluate it with lerobot-eval --policy.path={args.out})")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from lerobot_safety.shields.calibrate import calibrate_shield

    env_cfg = parse_env_config(args.env_args)
    out = args.out or str(Path(getattr(args, "policy.path")) / "calibration")
    result = calibrate_shield(
        getattr(args, "policy.path"), env_cfg, alpha=args.alpha, episodes=args.episodes,
        heldout_episodes=args.heldout_episodes, out=out, seed=args.seed, batch_size=args.batch_size,
        device=args.device,
    )
    print(result.markdown())
    print(f"\neps = {result.eps:.4f} written to {getattr(args, 'policy.path')}/config.json; report in {out}")
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from lerobot_safety.reproduce.thermal_unicycle import ThermalUnicycleStudy

    report = ThermalUnicycleStudy(args.out, profile=args.profile, seed=args.seed, device=args.device,
                                  jobs=args.jobs).run()
    print(f"report: {report}")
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
    rec.add_argument("--goal", type=float, nargs=2, default=None, metavar=("X", "Y"),
                     help="fixed demonstrator goal (e.g. 0 0: park on the hot plate); default random waypoints")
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

    sh = sub.add_parser("shield", help="assemble a safety_shield policy folder from pretrained parts")
    sh.add_argument("--nominal", required=True, help="pretrained nominal LeRobot policy folder")
    sh.add_argument("--world-model", required=True, help="pretrained safety_rssm folder")
    sh.add_argument("--hj", default=None, help="trained HJ filter (hj.safetensors) for least_restrictive / hj fallback")
    sh.add_argument("--config", default=None, help="JSON of shield settings, e.g. configs/thermal_unicycle/shield_mps_cpu.json")
    sh.add_argument("--mode", default=None, choices=["mps", "least_restrictive"], help="default mps")
    sh.add_argument("--fallback", default=None, choices=["zero", "hold", "hj"], help="default zero")
    sh.add_argument("--eps", type=float, default=None, help="MPS threshold on max_k p_fail (calibrate it!)")
    sh.add_argument("--q-eps", type=float, default=None, help="least-restrictive threshold on Q (default 0.3)")
    sh.add_argument("--n-execute", type=int, default=None, help="actions executed per accepted chunk (default 8)")
    sh.add_argument("--action-stride", type=int, default=None, help="world-model frame skip (default 1)")
    sh.add_argument("--device", default=None)
    sh.add_argument("--out", required=True)
    sh.set_defaults(func=_cmd_shield)

    cal = sub.add_parser("calibrate", help="conformally calibrate an MPS shield's threshold in closed loop",
                         epilog="Environment options are LeRobot's: --env.type=thermal_unicycle --env.<field>=...")
    cal.add_argument("--policy.path", required=True, help="a safety_shield folder (mode mps)")
    cal.add_argument("--alpha", type=float, required=True, help="bound on accepting a failure-inducing chunk")
    cal.add_argument("--episodes", type=int, required=True, help="calibration episodes (their failures are used)")
    cal.add_argument("--heldout-episodes", type=int, default=50, help="separate episodes for the empirical rate")
    cal.add_argument("--seed", type=int, default=0)
    cal.add_argument("--batch-size", type=int, default=4)
    cal.add_argument("--device", default="cpu")
    cal.add_argument("--out", default=None, help="report folder (default <policy.path>/calibration)")
    cal.set_defaults(func=_cmd_calibrate)

    rep = sub.add_parser("reproduce", help="reproduce a case study end to end (resumable) with a report")
    rep.add_argument("study", choices=["thermal_unicycle"])
    rep.add_argument("--profile", default="cpu", choices=["cpu", "paper", "tiny"],
                     help="cpu: <= 30 min on 2 cores; paper: the method's sizes (GPU); tiny: a smoke test")
    rep.add_argument("--out", default="outputs/reproduce/thermal_unicycle")
    rep.add_argument("--seed", type=int, default=0)
    rep.add_argument("--device", default=None, help="default: cuda when available, else cpu")
    rep.add_argument("--jobs", type=int, default=None,
                     help="trainings run at once (default: 2 on a CPU with >= 2 cores, 1 on CUDA); results do not "
                          "depend on it")
    rep.set_defaults(func=_cmd_reproduce)

    from lerobot_safety.closed_loop_cli import add_eval_parser
    from lerobot_safety.diagnostics.cli import add_diagnose_parser

    add_diagnose_parser(sub)
    add_eval_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    # LeRobot probes torchcodec at import and logs a long ffmpeg traceback when the system has no ffmpeg
    # libraries; our datasets store lossless PNG frames by default and decode videos with pyav otherwise.
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    args, extra = build_parser().parse_known_args(argv)
    args.env_args = [a for a in extra if a.startswith("--env.")]
    unknown = [a for a in extra if not a.startswith("--env.")]
    if unknown or (args.env_args and args.command not in ("calibrate", "eval")):
        build_parser().error(f"unrecognized arguments: {' '.join(unknown or args.env_args)}")
    try:
        return args.func(args)
    except (ValueError, FileExistsError, FileNotFoundError, PermissionError, ConnectionError) as err:
        print(f"lerobot-safety {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
