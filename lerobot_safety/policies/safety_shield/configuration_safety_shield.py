"""Config of ``safety_shield``: a nominal LeRobot policy wrapped by a world-model safety shield.

Two modes share this one wrapper (observation checks, online latent filtering, fallbacks, logging):

* ``mps``: model-predictive shielding. At each replanning point the nominal's *whole* predicted chunk is
  rolled through the world model from the current filtered latent; if ``max_k p_fail < eps`` the first
  ``n_execute`` actions are queued, otherwise the fallback acts and the shield replans next step.
* ``least_restrictive``: the latent HJ filter. Every step ``a_nom`` is executed iff
  ``Q(z, a_nom) > q_eps``, else the learned fallback actor acts.

Fallbacks (``fallback``): ``zero`` (all-zero action in env units, e.g. zero end-effector motion),
``hold`` (repeat the last executed action) or ``hj`` (the HJ fallback actor, un-normalised to env units).

Paths point at pretrained folders when a shield is first assembled: ``nominal_path`` (any LeRobot
policy), ``world_model_path`` (``safety_rssm``), ``hj_path`` (an ``hj_filter`` folder trained on that same
world model, or a bare HJ-networks safetensors file). ``save_pretrained`` copies everything into one
self-contained folder (``nominal/``, ``world_model/``, ``hj_filter/`` or ``hj.safetensors``, each with its
processors) and the saved config refers to those; loading with any part missing is an error.

A saved shield is sealed: ``record`` holds the ``eps`` it runs with, the calibration it came from (``alpha``,
``n``; none for a hand-set ``eps``), the sha256 of every part file and a checksum over the config and the
parts. Loading checks all of it, so a hand-edited or missing ``eps``, a swapped or damaged part is an error.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from lerobot_safety.policies.untrained_config import UntrainedPolicyConfig

SHIELD_MODES = ("mps", "least_restrictive")
FALLBACKS = ("zero", "hold", "hj")


def check_eps(eps) -> float:
    """``eps`` as a float in ``(0, 1)``, else a ``ValueError`` that says what the value would do."""
    if isinstance(eps, bool) or not isinstance(eps, int | float) or not 0.0 < float(eps) < 1.0:
        raise ValueError(
            f"eps must lie strictly between 0 and 1, got {eps!r}: a chunk is accepted iff max p_fail < eps, so "
            "eps >= 1 would accept every chunk (the shield switched off) and eps <= 0 none"
        )
    return float(eps)


@PreTrainedConfig.register_subclass("safety_shield")
@dataclass
class SafetyShieldConfig(UntrainedPolicyConfig):
    mode: str = "mps"
    nominal_path: str | None = None
    world_model_path: str | None = None
    hj_path: str | None = None
    # MPS: accept a chunk iff max_k p_fail < eps, 0 < eps < 1 (enabled=False: accept every finite chunk).
    eps: float = 0.5
    enabled: bool = True
    n_execute: int = 8
    # The world model's frame_skip (env steps per world-model step): null takes it from the world model; a
    # value that contradicts it is an error (see resolve_action_stride).
    action_stride: int | None = None
    rollout_horizon: int | None = None  # at most this many imagined world-model steps (null: the whole chunk)
    p_fail_temperature: float = 1.0
    # Input envelope: an observation value or a nominal action further than envelope_margin x (max - min)
    # outside the [min, max] of the world model's training data (its saved dataset statistics, per key and
    # channel) is a fault: the shield falls back and names the key. null disables the range check.
    envelope_margin: float | None = 0.5
    # Names of the channels of a checked key ({key: [name, ...]}, e.g. the dataset's feature names): only for
    # naming the offending channels when a value leaves the envelope (unnamed: key[index]).
    channel_names: dict | None = None
    # least_restrictive: execute a_nom iff Q(z, a_nom) > q_eps (paper 0.3).
    q_eps: float = 0.3
    fallback: str = "zero"
    calibration: dict | None = None  # written by `lerobot-safety calibrate`
    record: dict | None = None  # written on save (see the module docstring), checked on load

    def __post_init__(self):
        super().__post_init__()
        if self.mode not in SHIELD_MODES:
            raise ValueError(f"mode must be one of {SHIELD_MODES}, got {self.mode!r}")
        if self.fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}, got {self.fallback!r}")
        if (self.mode == "least_restrictive" or self.fallback == "hj") and self.hj_path is None:
            raise ValueError(f"mode={self.mode!r} / fallback={self.fallback!r} needs hj_path (a trained HJ filter)")
        if self.n_execute < 1 or (self.action_stride is not None and self.action_stride < 1):
            raise ValueError("n_execute and action_stride must be >= 1 (action_stride null: the world model's)")
        check_eps(self.eps)
        if self.envelope_margin is not None and not self.envelope_margin >= 0:
            raise ValueError(f"envelope_margin must be >= 0 or null, got {self.envelope_margin!r}")

    def resolve_action_stride(self, frame_skip: int) -> int:
        """Set ``action_stride`` to the world model's ``frame_skip`` (if null) and return it; refuse another value."""
        if self.action_stride is not None and self.action_stride != frame_skip:
            raise ValueError(
                f"action_stride={self.action_stride} contradicts the world model's frame_skip={frame_skip} (env steps "
                f"per world-model step): the shield must filter and imagine on the model's clock; leave "
                f"action_stride unset (null) to take it from the world model"
            )
        self.action_stride = int(frame_skip)
        return self.action_stride

    def validate_features(self) -> None:
        if self.nominal_path is None or self.world_model_path is None:
            raise ValueError("safety_shield needs --policy.nominal_path and --policy.world_model_path")
