"""Latent world models of ``lerobot_safety`` (pure PyTorch cores; the LeRobot policy types wrap them).

* :mod:`lerobot_safety.world_models.rssm`: the DreamerV3-style RSSM with a failure-margin head
  (Thermal Unicycle, Wax Melting), wrapped by the ``safety_rssm`` policy type.
* :mod:`lerobot_safety.world_models.vit`: the DINO-WM-style ViT token world model with tactile AdaLN
  conditioning and a failure classifier (Rice Pouring), wrapped by the ``safety_vit_wm`` policy type.
"""

from lerobot_safety.world_models.rssm import (
    CNN_NORMS,
    RSSM,
    STATE_MODALITY,
    LatentState,
    RSSMConfig,
    RSSMHyperParams,
    RSSMLossOutput,
    conv_norm,
    diag_gaussian_kl,
    hinge_margin_loss,
    margin_sign_metrics,
)

__all__ = [
    "CNN_NORMS",
    "RSSM",
    "STATE_MODALITY",
    "LatentState",
    "RSSMConfig",
    "RSSMHyperParams",
    "RSSMLossOutput",
    "conv_norm",
    "diag_gaussian_kl",
    "hinge_margin_loss",
    "margin_sign_metrics",
]
