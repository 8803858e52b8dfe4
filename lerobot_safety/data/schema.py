"""The safety-dataset schema: ordinary LeRobot v3 features plus per-frame safety labels.

Every dataset of the product (simulated or recorded on a real robot) uses these keys:

==================================  =========  =====================================================
key                                 dtype      meaning
==================================  =========  =====================================================
``observation.images.<modality>``   image      ``HxWx3`` uint8 camera stream; modality one of
                                               ``rgb``, ``ir`` (grey, stored with 3 channels),
                                               ``tactile`` (GelSight-like image, 3 channels)
``observation.state``               float32    what the robot knows about itself (proprioception)
``action``                          float32    the control actually applied after this frame
``observation.environment_state``   float32    privileged ground truth (e.g. ``heat``): for
                                               evaluation and diagnostics only, never a model input
``observation.failure``             float32    ``1.0`` iff the safety constraint is violated at
                                               this frame, ``0.0`` otherwise (shape ``(1,)``)
``observation.terminal`` (optional) float32    ``1.0`` on the last frame of an episode that the env
                                               *terminated* (its action left the valid state space),
                                               ``0.0`` elsewhere, also on the last frame of an episode
                                               cut by the time limit: LeRobot's ``next.done`` without
                                               truncations, stored where training windows reach it
==================================  =========  =====================================================

Frame ``t`` holds the observation ``o_t``, the action ``a_t`` applied after observing it and the label
``l_t`` of ``o_t``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

FAILURE_KEY = "observation.failure"
TERMINAL_KEY = "observation.terminal"
ENV_STATE_KEY = OBS_ENV_STATE
STATE_KEY = OBS_STATE
ACTION_KEY = ACTION
MODALITIES = ("rgb", "ir", "tactile")
PRIVILEGED_KEYS = (ENV_STATE_KEY, FAILURE_KEY)


def image_key(modality: str) -> str:
    if modality not in MODALITIES:
        raise ValueError(f"unknown image modality {modality!r}; expected one of {MODALITIES}")
    return f"{OBS_IMAGES}.{modality}"


def safety_features(
    image_shapes: Mapping[str, tuple[int, int]],
    state_names: Sequence[str],
    action_names: Sequence[str],
    env_state_names: Sequence[str] | None = None,
    use_videos: bool = False,
    terminal: bool = False,
) -> dict[str, dict]:
    """LeRobot ``features`` dict of a safety dataset.

    ``image_shapes`` maps each recorded modality (any subset of ``rgb``, ``ir``, ``tactile``) to its
    ``(height, width)``; images are always stored with 3 channels. ``terminal`` adds ``observation.terminal``.
    """
    if not image_shapes:
        raise ValueError("a safety dataset needs at least one image modality (rgb, ir or tactile)")
    features: dict[str, dict] = {}
    for modality, shape in image_shapes.items():
        height, width = (int(s) for s in shape)
        if height < 1 or width < 1:
            raise ValueError(f"image shape of {modality!r} must be positive, got {shape}")
        features[image_key(modality)] = {
            "dtype": "video" if use_videos else "image",
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        }
    for key, names in ((STATE_KEY, state_names), (ACTION_KEY, action_names)):
        if not names:
            raise ValueError(f"{key} needs at least one named dimension")
        features[key] = {"dtype": "float32", "shape": (len(names),), "names": list(names)}
    if env_state_names:
        features[ENV_STATE_KEY] = {
            "dtype": "float32",
            "shape": (len(env_state_names),),
            "names": list(env_state_names),
        }
    features[FAILURE_KEY] = {"dtype": "float32", "shape": (1,), "names": ["failure"]}
    if terminal:
        features[TERMINAL_KEY] = {"dtype": "float32", "shape": (1,), "names": ["terminal"]}
    return features


def recorded_modalities(features: Mapping[str, dict]) -> list[str]:
    """Image modalities present in a dataset's ``features``, in canonical order."""
    return [m for m in MODALITIES if f"{OBS_IMAGES}.{m}" in features]


def check_safety_dataset_features(features: Mapping[str, dict], required_modalities: Sequence[str] = ()) -> None:
    """Raise a clear ``ValueError`` if ``features`` is not a safety dataset (e.g. it has no labels)."""
    missing = [k for k in (FAILURE_KEY, STATE_KEY, ACTION_KEY) if k not in features]
    if missing:
        hint = (
            f" The per-frame safety label {FAILURE_KEY!r} is missing: record the dataset with "
            "`lerobot-safety record` or the SafetyDatasetWriter." if FAILURE_KEY in missing else ""
        )
        raise ValueError(f"not a safety dataset: missing feature(s) {missing}.{hint}")
    absent = [m for m in required_modalities if f"{OBS_IMAGES}.{m}" not in features]
    if absent:
        raise ValueError(
            f"the dataset has no image stream(s) {absent}; it records {recorded_modalities(features)}"
        )
