"""``lerobot-safety diagnose observability|rollout|horizon``: argparse wiring of :mod:`lerobot_safety.diagnostics`.

:func:`add_parsers` registers the ``diagnose`` command (with its three subcommands) on the
subparsers object of the ``lerobot-safety`` parser; each subcommand sets ``func`` like the other
commands, returning an exit code.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _episodes_arg(text: str) -> list[int]:
    """``"3,5,7"``, ``"10-19"`` or a mix (``"0-4,9"``) -> sorted episode indices."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            lo, hi = part.split("-", 1)
            try:
                lo_i, hi_i = int(lo), int(hi)
            except ValueError:
                raise argparse.ArgumentTypeError(f"bad episode range {part!r} (expected e.g. 10-19)") from None
            if hi_i < lo_i:
                raise argparse.ArgumentTypeError(f"empty episode range {part!r}")
            out.update(range(lo_i, hi_i + 1))
        else:
            out.add(int(part))
    if not out:
        raise argparse.ArgumentTypeError("no episode given")
    return sorted(out)


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True, help="safety dataset folder (LeRobot v3)")
    p.add_argument("--repo-id", default=None, help="repo id of the dataset (default local/<folder name>)")
    p.add_argument("--out", required=True, help="output folder (JSON, Markdown, PNG)")
    sel = p.add_mutually_exclusive_group()
    sel.add_argument("--episodes", type=_episodes_arg, default=None,
                     help="trajectories to use, e.g. '0-19,25' (default: the world models' held-out episodes)")
    sel.add_argument("--splits", default=None, help="splits JSON (lerobot_safety.data.splits.save_splits)")
    p.add_argument("--split", default="test", help="split of --splits to use (default: test)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def _print_md(path: Path) -> None:
    print(path.read_text())


def _cmd_observability(args: argparse.Namespace) -> int:
    from lerobot_safety.diagnostics.pipeline import diagnose_observability

    diagnose_observability(
        args.dataset, args.out, world_model=args.world_model, repo_id=args.repo_id, episodes=args.episodes,
        splits_file=args.splits, split=args.split, modalities=args.modalities, raw_size=args.raw_size,
        raw_features=args.raw_features, seeds=args.seeds, l2=args.l2, device=args.device,
        batch_size=args.batch_size, progress=not args.no_progress,
    )
    _print_md(Path(args.out) / "observability.md")
    print(f"wrote {Path(args.out) / 'observability.json'}, observability.md, observability.png")
    return 0


def _cmd_rollout(args: argparse.Namespace) -> int:
    from lerobot_safety.diagnostics.pipeline import diagnose_rollout

    if len(args.world_model) > 2:
        raise ValueError(f"--world-model can be given once or twice; got {len(args.world_model)}")
    diagnose_rollout(
        args.dataset, args.world_model, args.out, history=args.history, horizon=args.horizon,
        latent_history=args.latent_history, stride=args.stride, max_windows=args.max_windows,
        repo_id=args.repo_id, episodes=args.episodes, splits_file=args.splits, split=args.split,
        n_strips=args.strips, seed=args.seed, device=args.device, batch_size=args.batch_size,
        progress=not args.no_progress,
    )
    _print_md(Path(args.out) / "rollout.md")
    print(f"wrote {Path(args.out) / 'rollout.json'}, rollout.md and PNG plots")
    return 0


def _cmd_horizon(args: argparse.Namespace) -> int:
    from lerobot_safety.cli.data import parse_options
    from lerobot_safety.diagnostics.pipeline import diagnose_horizon

    diagnose_horizon(
        args.dataset, args.world_model, args.out, env=args.env, actions=args.actions,
        options=parse_options(args.option or []), history=args.history, env_horizon=args.env_horizon,
        starts=args.starts, quantity_range=tuple(args.quantity_range) if args.quantity_range else None,
        repo_id=args.repo_id, episodes=args.episodes, splits_file=args.splits, split=args.split, seed=args.seed,
        device=args.device, batch_size=args.batch_size, progress=not args.no_progress,
    )
    _print_md(Path(args.out) / "horizon.md")
    print(f"wrote {Path(args.out) / 'horizon.json'}, horizon.md, horizon_scatter.png")
    return 0


def add_parsers(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``diagnose observability``, ``diagnose rollout`` and ``diagnose horizon`` on ``subparsers``;
    returns the ``diagnose`` parser."""
    diag = subparsers.add_parser("diagnose", help="observability and open-loop diagnostics of world models")
    sub = diag.add_subparsers(dest="diagnose_command", required=True)

    obs = sub.add_parser(
        "observability",
        help="mutual-information probe of each modality's encoder branch (or raw signal) for the safety label",
        description="One row per modality (and their concatenation): normalised MI I/H(Y) with its 95% "
                    "cluster-bootstrap interval, MI bits, accuracy, "
                    "balanced accuracy. With --world-model: embeddings of the model's encoder branches on "
                    "trajectories it never saw. Without: raw-signal embeddings (downsampled pixels and "
                    "intensity statistics), the method's observation-signal table.",
    )
    _add_common(obs)
    obs.add_argument("--world-model", default=None, help="safety_rssm checkpoint folder (omit: raw signals)")
    obs.add_argument("--modalities", nargs="+", default=None,
                     help="image modalities (default: those the world model reads, or every recorded one)")
    obs.add_argument("--raw-size", type=int, default=8, help="raw signal: downsampled image size (default 8)")
    obs.add_argument("--raw-features", default="stats", choices=["pixels", "stats", "pixels+stats"],
                     help="raw signal: per-channel intensity statistics (default), --raw-size pooled pixels, or both")
    obs.add_argument("--seeds", type=int, nargs="+", default=list(range(10)),
                     help="seeds of the 5-fold trajectory cross-fitting; median, mean ± std and the mean 95%% "
                          "bootstrap interval are reported (default 0..9)")
    obs.add_argument("--l2", type=float, nargs="+", default=None,
                     help="candidate L2 penalties of the linear probe, chosen by nested cross-validation "
                          "(default: lerobot_safety.diagnostics.stats.L2_GRID)")
    obs.set_defaults(func=_cmd_observability)

    roll = sub.add_parser(
        "rollout",
        help="open-loop safety classification of one or two world models (TS/FS/FU/TU, F1)",
        description="From held-out windows: filter --history frames, imagine --horizon steps under the "
                    "recorded actions, classify each imagined step unsafe iff l(z) < 0 and compare with the "
                    "labels. With two models also the table restricted to samples where they disagree. "
                    "Latent-state check: classification of the posterior after --latent-history steps.",
    )
    _add_common(roll)
    roll.add_argument("--world-model", action="append", required=True,
                      help="safety_rssm checkpoint folder; give it twice to compare two models")
    roll.add_argument("--history", type=int, default=3)
    roll.add_argument("--horizon", type=int, default=16)
    roll.add_argument("--latent-history", type=int, default=5)
    roll.add_argument("--stride", type=int, default=1, help="frames between window starts (default 1)")
    roll.add_argument("--max-windows", type=int, default=None, help="subsample at most this many windows")
    roll.add_argument("--strips", type=int, default=3, help="number of real-vs-imagined strips per model")
    roll.add_argument("--seed", type=int, default=0)
    roll.set_defaults(func=_cmd_rollout)

    hor = sub.add_parser(
        "horizon",
        help="imagined vs true time to failure from held-out states under a fixed action sequence",
        description="From held-out safe states: filter --history world-model steps, imagine under a fixed action "
                    "sequence until the margin turns negative (env steps = world-model steps x frame_skip), and "
                    "compare with the env reset to the same recorded state and run under the same actions until "
                    "its safety quantity crosses the threshold. Per model: median relative error, fraction "
                    "predicted too late, fraction never predicted within the imagined span, false alarms.",
    )
    _add_common(hor)
    hor.add_argument("--world-model", action="append", required=True,
                     help="world-model checkpoint folder (repeatable: models are compared on the same starts)")
    hor.add_argument("--env", default=None, help="registered env of the dataset (default: by its robot_type)")
    hor.add_argument("--actions", default="zero",
                     help="'zero' (the all-zero env action), 'constant:A1,A2,...' (one env action at every step, "
                          "e.g. constant:0,2) or 'demo:NAME' (the env's demonstrator NAME, run in the true env; "
                          "the model imagines its recorded actions), e.g. demo:stay, demo:goal")
    hor.add_argument("--option", action="append", default=None, metavar="KEY=VALUE",
                     help="demonstrator option, JSON value (repeatable), e.g. goal=[1.0,0.0]")
    hor.add_argument("--history", type=int, default=3, help="filtered world-model steps before each start")
    hor.add_argument("--env-horizon", type=int, default=240,
                     help="env steps each model imagines (ceil(N / frame_skip) world-model steps; default 240)")
    hor.add_argument("--starts", type=int, default=200, help="held-out start states drawn (default 200)")
    hor.add_argument("--quantity-range", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                     help="only starts whose recorded safety quantity lies in [LO, HI], e.g. 0.7 0.8 for heat")
    hor.add_argument("--seed", type=int, default=0)
    hor.set_defaults(func=_cmd_horizon)
    return diag
