"""Checks of a dataset's features against what a world-model policy type reads (one place for both types)."""

from __future__ import annotations

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_safety.world_models.base import STATE_MODALITY, modality_key

__all__ = ["check_modality_feature"]


def check_modality_feature(modality: str, feature: PolicyFeature | None, *, role: str = "input",
                           available: str = "", image_size: int | None = None, multiple: int = 1,
                           multiple_reason: str = "") -> None:
    """Raise a ``ValueError`` naming the key unless ``feature`` can feed ``modality``.

    Images must be ``(C, H, W)`` features of ``image_size`` (if given) square, with ``H`` and ``W`` multiples of
    ``multiple`` (``multiple_reason`` says why); ``state`` must be a STATE feature. ``available`` describes
    what the dataset has, for the message when the feature is missing.
    """
    key = modality_key(modality)
    if feature is None:
        raise ValueError(f"{role} modality {modality!r} ({key}) is not in the dataset; {available}"
                         + ("; observation.state is missing" if modality == STATE_MODALITY else ""))
    expected = FeatureType.STATE if modality == STATE_MODALITY else FeatureType.VISUAL
    if feature.type is not expected:
        raise ValueError(f"{key} must be a {expected.value} feature, got {feature.type.value}")
    if expected is not FeatureType.VISUAL:
        return
    if len(feature.shape) != 3:
        raise ValueError(f"{key} must be a (C, H, W) image, got shape {tuple(feature.shape)}")
    _c, h, w = feature.shape
    if image_size is not None and (h, w) != (image_size, image_size):
        raise ValueError(f"{key} has images of {h}x{w} but the config expects image_size={image_size}: "
                         f"record the dataset with that --image-size or set --policy.image_size={h}")
    if h % multiple or w % multiple:
        raise ValueError(f"{key} is {h}x{w}; {multiple_reason} the size must be a multiple of {multiple}")
