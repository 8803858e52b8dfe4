"""``lerobot-safety configs [STUDY/NAME]``: list the shipped ``lerobot-train`` configs, or print one's path.

A wheel install has no ``configs/`` folder next to the user's work; this gives the path for
``lerobot-train --config_path $(lerobot-safety configs thermal_unicycle/rssm_mm_cpu) ...``.
"""

from __future__ import annotations

import argparse


def _cmd_configs(args: argparse.Namespace) -> int:
    from lerobot_safety.reproduce.configs import config_path, shipped_configs

    if args.name:
        print(config_path(args.name))
        return 0
    for study, names in shipped_configs().items():
        print(f"{study}:")
        for name in names:
            print(f"  {study}/{name}")
    return 0


def add_parsers(sub) -> None:
    cfg = sub.add_parser("configs", help="list the shipped lerobot-train configs, or print the path of one",
                         description=__doc__.splitlines()[0])
    cfg.add_argument("name", nargs="?", default=None, help="STUDY/NAME, e.g. thermal_unicycle/rssm_mm_cpu")
    cfg.set_defaults(func=_cmd_configs)
