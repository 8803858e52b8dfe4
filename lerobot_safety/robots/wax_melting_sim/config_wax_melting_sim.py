"""Config of the simulated FR3 Wax Melting work cell as a LeRobot robot type."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.robots.config import RobotConfig


@RobotConfig.register_subclass("wax_melting_sim")
@dataclass(kw_only=True)
class WaxMeltingSimConfig(RobotConfig):
    """Simulated FR3 holding a pan of wax over a hot plate (:mod:`lerobot_safety.envs.wax_melting`).

    ``episode_steps``: after this many actions the simulation starts a new episode from its
    ``init_distribution`` (``data`` or ``closed_loop``), as a person would reset a real cell; with
    ``lerobot-record`` set it to ``(episode_time_s + reset_time_s) * fps``. ``0``: never. Episode ``i`` is
    seeded with ``seed + i``.
    """

    id: str | None = "wax_sim"
    image_size: int = 64
    init_distribution: str = "data"
    episode_steps: int = 0
    seed: int = 0

    def __post_init__(self):
        super().__post_init__()
        if self.init_distribution not in ("data", "closed_loop"):
            raise ValueError(f"init_distribution must be 'data' or 'closed_loop', got {self.init_distribution!r}")
        if self.episode_steps < 0:
            raise ValueError(f"episode_steps must be >= 0, got {self.episode_steps}")
