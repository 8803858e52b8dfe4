"""The one strict loader: a saved world-model policy folder -> the world-model protocol plus its processors.

Every consumer (shields, the HJ filter, diagnostics, closed loop) loads world models here. A world-model
policy type exposes its :class:`~lerobot_safety.world_models.base.LatentWorldModel` as the attribute
``world_model`` (``safety_rssm`` today); loading is strict (every weight present, see
:func:`lerobot_safety.shields.nominal.load_policy_strict`) and a folder of any other policy type is an error.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import FeatureType
from lerobot.utils.constants import ACTION

from lerobot_safety.world_models.base import STATE_MODALITY, LatentWorldModel

__all__ = ["LoadedWorldModel", "as_loaded_world_model", "load_world_model"]


@dataclass
class LoadedWorldModel:
    """A world model ready to be fed dataset frames or env observations: the protocol (:attr:`model`), a
    label, the LeRobot policy that holds its weights and the pre/post-processors it was trained with.

    Built by :func:`load_world_model`; tests may build one around a bare model
    (``LoadedWorldModel(RSSMWorldModel(rssm), name="mm")``: no processors, i.e. inputs already in model units).
    ``held_out_episodes``: episodes the model never trained on (its ``val_episodes``), if known.
    """

    model: LatentWorldModel
    name: str = "world_model"
    preprocessor: Any = None
    held_out_episodes: list[int] | None = None
    path: Path | None = None
    policy: Any = None
    postprocessor: Any = None

    def __post_init__(self) -> None:
        if not isinstance(self.model, LatentWorldModel):
            raise TypeError(f"model must implement LatentWorldModel, got {type(self.model).__name__}")

    @property
    def image_inputs(self) -> list[str]:
        return list(self.model.image_inputs)

    @property
    def image_targets(self) -> list[str]:
        return [m for m in self.model.reconstruction_targets if m != STATE_MODALITY]

    @property
    def device(self) -> torch.device:
        return self.model.device

    @property
    def input_features(self) -> dict[str, Any]:
        """The dataset features the model reads (``observation.*``), as its LeRobot config lists them."""
        return {k: ft for k, ft in self.policy.config.input_features.items() if ft.type is not FeatureType.ACTION}

    @property
    def action_feature(self):
        return self.policy.config.output_features[ACTION]

    def action_normalizer(self):
        from lerobot_safety.shields.nominal import action_normalizer

        return action_normalizer(self.preprocessor)

    def eval(self) -> LoadedWorldModel:
        if self.policy is not None:
            self.policy.eval()
        return self


def _model_name(path: Path) -> str:
    skip = {"pretrained_model", "checkpoints", "last"}
    for part in reversed(path.resolve().parts):
        if part not in skip and not part.isdigit():
            return part
    return path.name


def as_loaded_world_model(policy: Any, preprocessor: Any, postprocessor: Any, name: str | None = None,
                          path: str | Path | None = None) -> LoadedWorldModel:
    """Wrap an already-built world-model policy (e.g. one a test just trained)."""
    wm = getattr(policy, "world_model", None)
    if not isinstance(wm, LatentWorldModel):
        where = f"{path} is" if path is not None else "it is"
        raise TypeError(f"{where} a {getattr(policy, 'name', type(policy).__name__)!r} policy, not a world model "
                        "(its policy type exposes no `world_model` implementing LatentWorldModel)")
    path = Path(path) if path is not None else None
    val = getattr(policy.config, "val_episodes", None)
    return LoadedWorldModel(wm, name or (_model_name(path) if path is not None else "world_model"), preprocessor,
                            list(val) if val else None, path, policy, postprocessor)


def load_world_model(path: str | Path, device: str | torch.device = "cpu", name: str | None = None) -> LoadedWorldModel:
    """Load a saved world-model folder strictly (missing or reshaped weights are an error)."""
    from lerobot_safety.checkpoints import CheckpointMismatchError
    from lerobot_safety.shields.nominal import load_policy_strict

    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"{path} is not a world-model checkpoint (no config.json)")
    try:
        policy, pre, post = load_policy_strict(path, str(device))
    except CheckpointMismatchError as err:
        raise ValueError(f"cannot load the world model {path}: {err}") from err
    return as_loaded_world_model(policy, pre, post, name=name, path=path).eval()
