"""Strict checkpoint loading, shared by every model of the package.

LeRobot's ``PreTrainedPolicy.from_pretrained`` loads with ``strict=False``: a checkpoint that lacks a
sub-model's weights would silently run with that sub-model at its random initialisation. For safety
software that is never acceptable, so every loader here compares the checkpoint's keys and shapes with
the model built from its config and raises :class:`CheckpointMismatchError` naming what differs.
"""

from __future__ import annotations

import contextvars
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open


class CheckpointMismatchError(RuntimeError):
    """A checkpoint is missing, or its weights do not match the model built from its config."""


# The name the shield code used first; kept so callers can catch either.
IncompleteCheckpointError = CheckpointMismatchError

_SHOWN = 8


def _shapes(tensors: Mapping[str, torch.Tensor]) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in tensors.items()}


def mismatch_report(expected: Mapping[str, tuple[int, ...]], found: Mapping[str, tuple[int, ...]]) -> str | None:
    """``None`` when ``found`` has exactly the keys and shapes of ``expected``, else a readable summary."""
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    reshaped = [f"{k} {found[k]} vs {expected[k]}" for k in sorted(set(found) & set(expected))
                if tuple(found[k]) != tuple(expected[k])]
    parts = [f"{what}: {keys[:_SHOWN]}{' ...' if len(keys) > _SHOWN else ''}"
             for what, keys in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", reshaped))
             if keys]
    return "; ".join(parts) or None


def load_state_dict_strict(module: torch.nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """Load ``state`` into ``module`` or raise :class:`CheckpointMismatchError` naming the differences."""
    problem = mismatch_report(_shapes(module.state_dict()), _shapes(state))
    if problem:
        raise CheckpointMismatchError(f"{source} does not match the model built from its config: {problem}")
    module.load_state_dict(state, strict=True)


def check_safetensors_file(module: torch.nn.Module, file: str | Path) -> None:
    """Raise unless the safetensors ``file`` holds exactly ``module``'s state-dict keys and shapes.

    Reads only the header (no tensor data), so it is cheap to run after LeRobot's own loading.
    """
    file = Path(file)
    if not file.is_file():
        raise CheckpointMismatchError(f"{file} is missing: refusing to run a model with random weights")
    with safe_open(str(file), framework="pt") as f:
        found = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}  # noqa: SIM118
    problem = mismatch_report(_shapes(module.state_dict()), found)
    if problem:
        raise CheckpointMismatchError(f"{file} does not match the model built from its config: {problem}")


_LOADING_PRETRAINED: contextvars.ContextVar[bool] = contextvars.ContextVar("lerobot_safety_loading", default=False)


class StrictPretrainedLoading:
    """Mixin for a ``PreTrainedPolicy`` subclass (list it first): ``from_pretrained`` loads the safetensors
    strictly (:func:`load_state_dict_strict`, whatever LeRobot's ``strict`` says) and, while it builds the
    model, :meth:`loading_pretrained` is True, so a constructor can skip work the checkpoint's weights
    replace (e.g. initialising from another run)."""

    loads_strictly = True

    @staticmethod
    def loading_pretrained() -> bool:
        return _LOADING_PRETRAINED.get()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: Any, *args: Any, **kwargs: Any) -> Any:
        token = _LOADING_PRETRAINED.set(True)
        try:
            return super().from_pretrained(pretrained_name_or_path, *args, **kwargs)
        finally:
            _LOADING_PRETRAINED.reset(token)

    @classmethod
    def _load_as_safetensor(cls, model: torch.nn.Module, model_file: str, map_location: str, strict: bool) -> Any:
        from lerobot.utils.device_utils import resolve_safetensors_device
        from safetensors.torch import load_file

        state = load_file(model_file, device=resolve_safetensors_device(map_location))
        load_state_dict_strict(model, state, f"{getattr(cls, 'name', cls.__name__)} checkpoint {model_file}")
        return model
