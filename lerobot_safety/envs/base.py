"""The safety-env contract: what an env declares so that generic code can record, label, evaluate and plot it.

An env package builds one :class:`EnvSpec` and registers it (:func:`lerobot_safety.registry.register_env`)
at import. Generic code reads only the spec:

* recording (:mod:`lerobot_safety.data.recording`): ``make_env`` (the data-collection distribution),
  ``demonstrators``, the schema (``fps``, ``state_names``, ``action_names``, ``env_state_names``,
  ``modalities``, ``robot_type``), and the safety label ``info["unsafe"]`` plus the privileged
  ``info[name]`` for each of ``env_state_names``;
* closed-loop summaries (:mod:`lerobot_safety.evaluation`): the privileged ``safety.quantity`` in every
  status record (``rollout_history()``), ``episode_rates`` (extra per-episode booleans such as "escaped")
  and an optional ``plot_episodes``;
* labelling recorded datasets (:mod:`lerobot_safety.data.labelling`, ``label --env``): ``safety.image_rule``;
* the CLI's choices (``record --env``, ``--policy``) and the Hub card (``card``).

The env itself is a gymnasium env with LeRobot's observation conventions: ``pixels = {modality: HxWx3
uint8}`` and ``agent_pos`` (float32, what the robot knows about itself); its ``info`` carries ``unsafe``,
``violated``, ``is_success`` and the privileged quantities; ``rollout_history()`` returns the per-step
status dicts (after reset, then after each step) for the closed-loop records. The history is cleared only
by a reset with ``options={lerobot.envs.utils.NEW_ROLLOUT_OPTION: True}`` (LeRobot's rollout starts that
way); gymnasium's same-step autoresets keep appending, so the history survives them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from lerobot.envs.utils import NEW_ROLLOUT_OPTION

from lerobot_safety.data.labelling import ImageRule

__all__ = ["Demonstrator", "EnvSpec", "EpisodeRate", "SafetyGymEnv", "SafetySpec"]

Demonstrator = Callable[[Mapping[str, Any], Mapping[str, Any]], np.ndarray]
"""A scripted controller for one episode: ``(observation, info) -> action [A]`` (env units)."""


@dataclass(frozen=True)
class SafetySpec:
    """The privileged safety quantity, its threshold and the label rule (unsafe iff ``quantity > threshold``).

    ``image_rule``: where the label is a rule over one recorded image stream (the env's own rule, exactly), the
    typed rule, so that ``lerobot-safety label --env <name>`` can label datasets recorded without labels
    (e.g. by the stock ``lerobot-record``); its threshold and quantity are the spec's.
    """

    quantity: str
    threshold: float
    label_rule: str
    quantity_label: str = ""
    image_rule: ImageRule | None = None

    def __post_init__(self) -> None:
        rule = self.image_rule
        if rule is not None and (rule.threshold != self.threshold or rule.quantity != self.quantity):
            raise ValueError(f"the image rule ({rule.quantity} > {rule.threshold}) must label the spec's own "
                             f"quantity and threshold ({self.quantity} > {self.threshold})")

    def is_unsafe(self, value: Any) -> np.ndarray:
        return np.asarray(value, dtype=np.float64) > self.threshold

    @property
    def axis_label(self) -> str:
        return self.quantity_label or f"{self.quantity} (privileged)"


@dataclass(frozen=True)
class EpisodeRate:
    """An extra closed-loop rate ``name``: episodes whose status reports ``key`` True at some step."""

    name: str
    key: str
    title: str


@dataclass(frozen=True)
class EnvSpec:
    """Everything generic code needs to know about one simulated env (see the module docstring)."""

    name: str
    gym_id: str
    entry_point: str
    fps: int
    robot_type: str
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    env_state_names: tuple[str, ...]
    modalities: tuple[str, ...]
    safety: SafetySpec
    # (image_size, max_steps) -> env in the data-collection distribution
    make_env: Callable[[int, int], Any]
    # demonstrator name -> factory(seed, **options) -> Demonstrator
    demonstrators: Mapping[str, Callable[..., Demonstrator]]
    default_demonstrator: str
    episode_rates: tuple[EpisodeRate, ...] = ()
    card: Path | None = None
    # (records, path, n) -> path: a picture of the first n closed-loop episodes
    plot_episodes: Callable[..., Path] | None = None
    default_image_size: int = 128
    default_max_steps: int = 100
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.default_demonstrator not in self.demonstrators:
            raise ValueError(f"env {self.name!r}: default demonstrator {self.default_demonstrator!r} is not one of "
                             f"{sorted(self.demonstrators)}")
        if self.safety.quantity not in self.env_state_names:
            raise ValueError(f"env {self.name!r}: the safety quantity {self.safety.quantity!r} must be one of its "
                             f"env_state_names {self.env_state_names}")

    def demonstrator(self, name: str, seed: int, **options: Any) -> Demonstrator:
        if name not in self.demonstrators:
            raise ValueError(f"env {self.name!r} has no demonstrator {name!r}; choose one of {sorted(self.demonstrators)}")
        return self.demonstrators[name](seed, **options)


class SafetyGymEnv(gym.Env):
    """Reset and rollout history shared by our envs.

    ``reset(options={"state": ...})`` starts from a given state (else :meth:`sample_initial_state`), through
    :meth:`reset_state` (default ``set_state(**state)``); the status of every reset and step goes to the
    rollout history (:meth:`record`), which only a reset with ``NEW_ROLLOUT_OPTION`` clears (see the module
    docstring). Subclasses implement ``sample_initial_state(rng)``, ``set_state(...)`` and ``_info(done)``.
    """

    def sample_initial_state(self, rng: np.random.Generator) -> Any:
        raise NotImplementedError

    def set_state(self, *args: Any, **kwargs: Any) -> Any:
        raise NotImplementedError

    def _info(self, done: bool) -> dict[str, Any]:
        raise NotImplementedError

    def reset_state(self, options: Mapping[str, Any]) -> Any:
        """The observation after setting the episode's initial state from ``options`` (or a sampled one)."""
        return self.set_state(**(options.get("state") or self.sample_initial_state(self.np_random)))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        obs = self.reset_state(options)
        info = self._info(done=False)
        if options.get(NEW_ROLLOUT_OPTION) or not hasattr(self, "_history"):
            self._history: list[dict[str, Any]] = []
        return obs, self.record(info)

    def record(self, info: dict[str, Any]) -> dict[str, Any]:
        """Append a status to the rollout history; returns it."""
        self._history.append(info)
        return info

    def rollout_history(self) -> list[dict[str, Any]]:
        """Privileged status after the rollout's reset and after every step since (for evaluation)."""
        return list(self._history)
