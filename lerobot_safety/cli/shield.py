"""``lerobot-safety shield | calibrate``: assemble a safety_shield folder, conformally calibrate its threshold."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_safety.cli.common import parse_env_config

SHIELD_OPTIONS = ("mode", "fallback", "eps", "q_eps", "n_execute", "action_stride", "device")


def _cmd_shield(args: argparse.Namespace) -> int:
    import lerobot_safety.policies  # noqa: F401  (registers our policy types)
    from lerobot_safety.policies.safety_shield.configuration_safety_shield import SafetyShieldConfig
    from lerobot_safety.policies.safety_shield.modeling_safety_shield import SafetyShieldPolicy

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


def add_parsers(sub) -> None:
    sh = sub.add_parser("shield", help="assemble a safety_shield policy folder from pretrained parts")
    sh.add_argument("--nominal", required=True, help="pretrained nominal LeRobot policy folder")
    sh.add_argument("--world-model", required=True, help="pretrained safety_rssm folder")
    sh.add_argument("--hj", default=None, help="trained HJ filter (hj.safetensors) for least_restrictive / hj fallback")
    sh.add_argument("--config", default=None, help="JSON of shield settings, e.g. $(lerobot-safety configs thermal_unicycle/shield_mps_cpu)")
    sh.add_argument("--mode", default=None, choices=["mps", "least_restrictive"], help="default mps")
    sh.add_argument("--fallback", default=None, choices=["zero", "hold", "hj"], help="default zero")
    sh.add_argument("--eps", type=float, default=None, help="MPS threshold on max_k p_fail (calibrate it!)")
    sh.add_argument("--q-eps", type=float, default=None, help="least-restrictive threshold on Q (default 0.3)")
    sh.add_argument("--n-execute", type=int, default=None, help="actions executed per accepted chunk (default 8)")
    sh.add_argument("--action-stride", type=int, default=None, help="the world model's frame skip (default: read from it; another value is an error)")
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
