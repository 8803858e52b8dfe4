"""``lerobot-safety`` command line: datasets, shields, calibration, diagnostics, closed-loop evaluation.

Training and evaluation use the stock ``lerobot-train`` / ``lerobot-eval`` (our policy and env types are
LeRobot plugins); this command covers what LeRobot has no command for. One module per group of
sub-commands, each with an ``add_parsers(subparsers)``.
"""

from __future__ import annotations

import argparse
import logging
import sys

from lerobot_safety.cli import configs, data, diagnose, label, reproduce, shield
from lerobot_safety.cli import eval as eval_cmd
from lerobot_safety.cli.common import parse_env_config

__all__ = ["build_parser", "main", "parse_env_config"]

# sub-commands that accept LeRobot-style --env.* arguments
ENV_ARG_COMMANDS = ("calibrate", "eval")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lerobot-safety", description=__doc__.splitlines()[0],
                                     epilog="--debug (anywhere on the command line): show the full traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True)
    for module in (data, label, shield, reproduce, configs, diagnose, eval_cmd):
        module.add_parsers(sub)
    return parser


def user_errors() -> tuple[type[BaseException], ...]:
    """Exceptions that describe bad input or a bad file rather than a bug: one line and exit 2 (``--debug``:
    the traceback). Our own errors derive from these (e.g. ``CheckpointMismatchError``, ``ShieldInputError``)."""
    from safetensors import SafetensorError

    from lerobot_safety.checkpoints import CheckpointMismatchError
    from lerobot_safety.data.durability import DatasetBusyError, DatasetRepairError

    return (ValueError, KeyError, TypeError, OSError, CheckpointMismatchError, SafetensorError, DatasetBusyError,
            DatasetRepairError)


def _message(err: BaseException) -> str:
    text = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    return f"{type(err).__name__}: {text}" if not isinstance(err, ValueError | KeyError) else text


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    # LeRobot probes torchcodec at import and logs a long ffmpeg traceback when the system has no ffmpeg
    # libraries; our datasets store lossless PNG frames by default and decode videos with pyav otherwise.
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    args, extra = build_parser().parse_known_args(argv)
    args.env_args = [a for a in extra if a.startswith("--env.")]
    unknown = [a for a in extra if not a.startswith("--env.")]
    if unknown or (args.env_args and args.command not in ENV_ARG_COMMANDS):
        build_parser().error(f"unrecognized arguments: {' '.join(unknown or args.env_args)}")
    try:
        return args.func(args)
    except user_errors() as err:
        if debug:
            raise
        print(f"lerobot-safety {args.command}: error: {_message(err)} (--debug shows the traceback)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
