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
