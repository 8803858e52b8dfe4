"""Helpers shared by the ``lerobot-safety`` sub-commands."""

from __future__ import annotations


def parse_env_config(env_args: list[str]):
    """An ``EnvConfig`` from LeRobot-style ``--env.type=... --env.<field>=...`` arguments (draccus)."""
    from dataclasses import make_dataclass

    import draccus
    from lerobot.envs.configs import EnvConfig

    import lerobot_safety.envs  # noqa: F401  (registers our env types)

    _Env = make_dataclass("_Env", [("env", EnvConfig)])  # real annotations for draccus
    if not any(a.startswith("--env.type") for a in env_args):
        raise ValueError("pass the environment as --env.type=<type> (e.g. --env.type=thermal_unicycle)")
    return draccus.parse(config_class=_Env, args=env_args).env
