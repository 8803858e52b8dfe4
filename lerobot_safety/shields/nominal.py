"""Loading pretrained LeRobot policies strictly, and getting a nominal policy's *whole* action chunk.

``from_pretrained`` in LeRobot loads with ``strict=False``: a checkpoint missing weights would silently keep
a random initialisation. Everything a shield loads goes through :func:`load_policy_strict`, which compares
the checkpoint's tensors with the model's state dict and raises on any difference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_IMAGES
from torch import Tensor

from lerobot_safety.checkpoints import (  # noqa: F401  (re-exported: callers catch it from here)
    CheckpointMismatchError,
    IncompleteCheckpointError,
    check_safetensors_file,
    verify_weights,
)

SAFETENSORS_NAME = "model.safetensors"


def check_checkpoint_complete(policy: torch.nn.Module, folder: str | Path) -> None:
    """Raise unless ``folder/model.safetensors`` holds exactly ``policy``'s state-dict keys and shapes."""
    check_safetensors_file(policy, Path(folder) / SAFETENSORS_NAME)


def load_policy_strict(folder: str | Path, device: str = "cpu") -> tuple[PreTrainedPolicy, Any, Any]:
    """Load ``(policy, preprocessor, postprocessor)`` from a pretrained folder; every weight must be there."""
    import lerobot_safety.policies  # noqa: F401  (our policy types must be registered to be loaded)

    folder = Path(folder)
    if not (folder / "config.json").is_file():
        raise FileNotFoundError(f"{folder} is not a pretrained policy folder (no config.json)")
    try:
        cfg = PreTrainedConfig.from_pretrained(folder)
    except Exception as err:  # JSON / draccus decoding errors name neither the file nor the field's folder
        raise ValueError(f"{folder / 'config.json'} is not a valid policy config ({type(err).__name__}: {err})") from err
    cfg.pretrained_path = folder
    cfg.device = device
    policy_cls = get_policy_class(cfg.type)
    if not getattr(policy_cls, "loads_strictly", False):  # (strict classes verify their own weights)
        verify_weights(folder / SAFETENSORS_NAME, required=False)  # stock LeRobot checkpoints have no manifest
    policy = policy_cls.from_pretrained(folder, config=cfg)
    if not getattr(policy_cls, "loads_strictly", False):  # classes that check their own parts say so
        check_checkpoint_complete(policy, folder)
    policy.to(device).eval()
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=str(folder), preprocessor_overrides={"device_processor": {"device": device}}
    )
    return policy, pre, post


def action_normalizer(pipeline: Any):
    """The step of a LeRobot preprocessor pipeline that normalises actions (``_normalize_action``)."""
    for step in pipeline.steps:
        if hasattr(step, "_normalize_action"):
            return step
    raise ValueError("the preprocessor has no action normaliser")


class NominalChunker:
    """Feeds observations to a nominal policy every step and returns its whole predicted chunk on demand.

    For LeRobot's diffusion policy the full chunk is ``diffusion.conditional_sample`` from the current
    observation onward (``predict_action_chunk`` would return only ``n_action_steps``); for any other
    policy it is ``predict_action_chunk``. Chunks are returned in the policy's *normalised* space; the
    caller un-normalises them with the policy's postprocessor.
    """

    def __init__(self, policy: PreTrainedPolicy):
        self.policy = policy
        self.is_diffusion = hasattr(policy, "diffusion") and hasattr(policy.diffusion, "conditional_sample")

    def reset(self) -> None:
        self.policy.reset()

    def _stack_images(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        batch = dict(batch)
        keys = list(getattr(self.policy.config, "image_features", {}) or {})
        if keys:
            batch[OBS_IMAGES] = torch.stack([batch[k] for k in keys], dim=-4)
        return batch

    def observe(self, batch: dict[str, Tensor]) -> None:
        """Record this step's (preprocessed) observation in the policy's observation history."""
        if self.is_diffusion:
            from lerobot.policies.utils import populate_queues

            if self.policy._queues is None:
                self.policy.reset()
            self.policy._queues = populate_queues(self.policy._queues, self._stack_images(batch))

    @torch.no_grad()
    def chunk(self, batch: dict[str, Tensor]) -> Tensor:
        """``[B, H, A]`` normalised actions from the current step on (call :meth:`observe` first)."""
        if not self.is_diffusion:
            out = self.policy.predict_action_chunk(batch)
            return out if out.dim() == 3 else out[:, None]
        cfg = self.policy.config
        queues = self.policy._queues
        stacked = {k: torch.stack(list(queues[k]), dim=1) for k in queues if len(queues[k]) > 0 and k != "action"}
        global_cond = self.policy.diffusion._prepare_global_conditioning(stacked)
        batch_size = global_cond.shape[0]
        actions = self.policy.diffusion.conditional_sample(batch_size, global_cond=global_cond)
        return actions[:, cfg.n_obs_steps - 1 :]
