"""HJ networks as a safetensors file: weights, target networks, action bounds and the config as metadata."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import Tensor, nn

from lerobot_safety.checkpoints import CheckpointMismatchError, load_safetensors, load_state_dict_strict
from lerobot_safety.hj.config import HJConfig
from lerobot_safety.hj.networks import HJNetworks

__all__ = ["CHECKPOINT_FORMAT", "load_hj_networks", "read_hj_checkpoint", "save_hj_networks"]

CHECKPOINT_FORMAT = "lerobot_safety.hj/1"


def save_hj_networks(nets: HJNetworks, path: str | Path, config: HJConfig | None = None) -> None:
    """Write ``nets.state_dict()`` with metadata (format, dims, widths, config) via ``safetensors``."""
    from safetensors.torch import save_file

    hidden = {
        "critic_hidden_dims": [m.out_features for m in nets.critic.net if isinstance(m, nn.Linear)][:-1],
        "actor_hidden_dims": [m.out_features for m in nets.actor.net if isinstance(m, nn.Linear)][:-1],
    }
    metadata = {
        "format": CHECKPOINT_FORMAT,
        "latent_dim": str(nets.latent_dim),
        "action_dim": str(nets.action_dim),
        "architecture": json.dumps(hidden),
        "config": json.dumps(config.to_dict() if config is not None else None),
    }
    state = {k: v.detach().cpu().contiguous() for k, v in nets.state_dict().items()}
    save_file(state, str(path), metadata=metadata)


def read_hj_checkpoint(path: str | Path) -> tuple[dict[str, Tensor], dict[str, str]]:
    """``(state dict, metadata)`` of a file of :func:`save_hj_networks`; raises if it is not one.

    Verified against its entry in the ``weights_manifest.json`` beside it when there is one."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"HJ checkpoint not found: {path}")
    state = load_safetensors(path, required=False)
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
    except SafetensorError as err:
        raise CheckpointMismatchError(f"{path} cannot be read as safetensors: {err}") from err
    if metadata.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not an HJ checkpoint (format={metadata.get('format')!r})")
    return state, metadata


def load_hj_networks(
    path: str | Path, device: str | torch.device = "cpu"
) -> tuple[HJNetworks, HJConfig | None]:
    """Rebuild :class:`HJNetworks` from a file of :func:`save_hj_networks` and load it strictly."""
    state, metadata = read_hj_checkpoint(path)
    arch = json.loads(metadata["architecture"])
    nets = HJNetworks(
        int(metadata["latent_dim"]),
        int(metadata["action_dim"]),
        arch["critic_hidden_dims"],
        arch["actor_hidden_dims"],
    )
    load_state_dict_strict(nets, state, f"HJ checkpoint {path}")  # also restores the action bounds (buffers)
    config_dict = json.loads(metadata.get("config", "null"))
    config = HJConfig.from_dict(config_dict) if config_dict is not None else None
    return nets.to(device).eval(), config
