"""Tiny pretrained models built from a recorded dataset, the way lerobot-train builds them (for tests)."""

from __future__ import annotations

from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.factory import make_policy, make_pre_post_processors


def save_with_processors(cfg, dataset_root: Path, out: Path, train_batches=None):
    """``make_policy`` + processors on the dataset's metadata, optionally a few training steps, then save."""
    meta = LeRobotDatasetMetadata(f"local/{Path(dataset_root).name}", root=dataset_root)
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    if train_batches:
        opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
        for batch in train_batches:
            loss, _ = policy.forward(pre(batch))
            opt.zero_grad()
            loss.backward()
            opt.step()
    policy.eval()
    out = Path(out)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def tiny_diffusion_config(image_size: int) -> DiffusionConfig:
    """RGB + state inputs only; 16-step chunk, 8 executed; no pretrained backbone download."""
    return DiffusionConfig(
        device="cpu",
        push_to_hub=False,
        n_obs_steps=1,
        horizon=16,
        n_action_steps=8,
        input_features={
            "observation.images.rgb": PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(4,)),
        },
        vision_backbone="resnet18",
        pretrained_backbone_weights=None,
        use_group_norm=True,
        crop_shape=None,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        spatial_softmax_num_keypoints=4,
        num_inference_steps=3,
    )


def tiny_rssm_config(variant: str = "mm", image_size: int = 16):
    from lerobot_safety.policies.safety_rssm.configuration_safety_rssm import SafetyRSSMConfig

    inputs = {"rgb": ["rgb"], "mm": ["rgb", "ir"], "rgb_mm": ["rgb"]}[variant]
    targets = ["rgb"] if variant == "rgb" else ["rgb", "ir"]
    return SafetyRSSMConfig(
        device="cpu", push_to_hub=False, input_modalities=inputs, reconstruction_targets=targets,
        image_size=image_size, seq_len=4, cnn_depth=4, cnn_multipliers=[1, 2], mlp_layers=1, mlp_units=16,
        deter=16, stoch=4, hidden=16, margin_units=16, val_fraction=0.0,
    )


def heat_world_model(frame_skip: int = 1, rate: float = 0.1, threshold: float = 0.8, image_size: int = 16):
    """A throw-away linear latent world model (no RSSM code) whose margin crosses zero at a known step.

    Latent ``z in R^1`` ("heat"), ``e(o)`` the mean IR brightness of a frame in ``[0, 1]``::

        filter   z_0 = e(o_0),  z_t = 0.5 (z_{t-1} + a_{t-1}[0]) + 0.5 e(o_t)
        imagine  z' = z + rate + a[0]          (one world-model step, ``frame_skip`` env steps)
        margin   l(z) = threshold - z          (unsafe iff z > threshold)

    So from ``z`` under zero actions the margin is negative first after ``floor((threshold - z) / rate) + 1``
    imagined steps."""
    from collections.abc import Mapping

    from torch import Tensor

    from lerobot_safety.world_models.base import LatentWorldModel

    class _Heat(LatentWorldModel):
        input_modalities = ("ir",)
        reconstruction_targets = ()
        action_dim = 2
        latent_dim = 1

        def __init__(self):
            self.modality_shapes = {"ir": (3, image_size, image_size)}
            self.frame_skip = frame_skip
            self.rate, self.threshold = rate, threshold

        def _embed(self, ir: Tensor) -> Tensor:
            return ir.mean(dim=(-3, -2, -1))[..., None]

        def filter(self, obs: Mapping[str, Tensor], actions: Tensor, is_first: Tensor | None = None) -> Tensor:
            latent, out = None, []
            for t in range(actions.shape[1]):
                prev = None if t == 0 else actions[:, t - 1]
                latent = self.filter_step(latent, {m: x[:, t] for m, x in obs.items()}, prev)
                out.append(latent)
            return torch.stack(out, 1)

        def filter_step(self, latent, obs, prev_action):
            e = self._embed(obs["ir"])
            return e if latent is None else 0.5 * (latent + prev_action[:, :1]) + 0.5 * e

        def imagine(self, latent: Tensor, actions: Tensor, sample: bool = False) -> Tensor:
            out = []
            for k in range(actions.shape[1]):
                latent = latent + self.rate + actions[:, k, :1]
                out.append(latent)
            return torch.stack(out, 1)

        def margin(self, latent: Tensor) -> Tensor:
            return self.threshold - latent[..., 0]

        def encode_modalities(self, obs):
            return {m: self._embed(x) for m, x in obs.items()}

    return _Heat()
