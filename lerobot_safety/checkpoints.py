"""Strict checkpoint loading, shared by every model of the package: the one place for weight integrity.

LeRobot's ``PreTrainedPolicy.from_pretrained`` loads with ``strict=False``: a checkpoint that lacks a
sub-model's weights would silently run with that sub-model at its random initialisation. For safety
software that is never acceptable, so every loader here compares the checkpoint's keys and shapes with
the model built from its config and raises :class:`CheckpointMismatchError` naming what differs.

Keys and shapes do not catch damaged tensor *data* (flipped bytes still load as finite numbers), so every
weights file our models save is listed with its sha256 in ``weights_manifest.json`` beside it
(:func:`write_weights_manifest`), and loading verifies it (:func:`verify_weights`,
:func:`load_safetensors`); a file that does not match is a :class:`CheckpointIntegrityError` naming it.
"""

from __future__ import annotations

import contextvars
import hashlib
import json
import os
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open


class CheckpointMismatchError(RuntimeError):
    """A checkpoint is missing, or its weights do not match the model built from its config."""


# The name the shield code used first; kept so callers can catch either.
IncompleteCheckpointError = CheckpointMismatchError

class CheckpointIntegrityError(CheckpointMismatchError):
    """A weights file does not match the checksum recorded when it was saved (or has none)."""


_SHOWN = 8
WEIGHTS_MANIFEST = "weights_manifest.json"
MANIFEST_FORMAT = "lerobot_safety.weights/1"


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def write_weights_manifest(folder: str | Path, names: Iterable[str] | None = None) -> Path:
    """Record the sha256 of weights files in ``folder/weights_manifest.json`` (atomically).

    ``names``: files of ``folder`` to (re-)record, default every ``*.safetensors`` directly in it; entries
    of other files already in the manifest are kept.
    """
    folder = Path(folder)
    manifest_file = folder / WEIGHTS_MANIFEST
    files = json.loads(manifest_file.read_text()).get("files", {}) if manifest_file.is_file() else {}
    for name in sorted(names) if names is not None else sorted(p.name for p in folder.glob("*.safetensors")):
        files[name] = sha256_file(folder / name)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{WEIGHTS_MANIFEST}.", suffix=".tmp")
    os.fchmod(fd, 0o644)  # mkstemp makes it private; the folder's other files are world-readable
    with os.fdopen(fd, "w") as f:
        json.dump({"format": MANIFEST_FORMAT, "files": files}, f, indent=2)
    os.replace(tmp, manifest_file)
    return manifest_file


def verify_weights(file: str | Path, required: bool = True) -> None:
    """Raise :class:`CheckpointIntegrityError` unless ``file`` matches its sha256 in the manifest beside it.

    ``required=False`` accepts a file without any manifest in its folder (e.g. a stock LeRobot checkpoint);
    a manifest that exists but lacks the file, or lists another checksum, is always an error.
    """
    file = Path(file)
    manifest_file = file.parent / WEIGHTS_MANIFEST
    if not manifest_file.is_file():
        if required:
            raise CheckpointIntegrityError(
                f"{file} has no {WEIGHTS_MANIFEST} beside it, so its weights cannot be verified "
                "(saved by an older version, or copied without it): save the model again"
            )
        return
    try:
        manifest = json.loads(manifest_file.read_text())
        expected = manifest["files"][file.name] if manifest.get("format") == MANIFEST_FORMAT else None
    except (json.JSONDecodeError, KeyError, TypeError):
        expected = None
    if expected is None:
        raise CheckpointIntegrityError(f"{manifest_file} is damaged or does not list {file.name}")
    if not file.is_file():
        raise CheckpointMismatchError(f"{file} is missing: refusing to run a model with random weights")
    if sha256_file(file) != expected:
        raise CheckpointIntegrityError(
            f"{file} does not match the sha256 recorded when it was saved: the weights were modified or damaged"
        )


def load_safetensors(file: str | Path, device: str = "cpu", required: bool = True) -> dict[str, torch.Tensor]:
    """Verify ``file`` (:func:`verify_weights`) and load its tensors; read errors name the file."""
    from safetensors.torch import load_file

    verify_weights(file, required=required)
    try:
        return load_file(str(file), device=device)
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointMismatchError(f"{file} cannot be read as safetensors: {err}") from err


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
    try:
        with safe_open(str(file), framework="pt") as f:
            found = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}  # noqa: SIM118
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointMismatchError(f"{file} cannot be read as safetensors: {err}") from err
    problem = mismatch_report(_shapes(module.state_dict()), found)
    if problem:
        raise CheckpointMismatchError(f"{file} does not match the model built from its config: {problem}")


_LOADING_PRETRAINED: contextvars.ContextVar[bool] = contextvars.ContextVar("lerobot_safety_loading", default=False)


class StrictPretrainedLoading:
    """Mixin for a ``PreTrainedPolicy`` subclass (list it first): ``from_pretrained`` loads the safetensors
    strictly (:func:`load_state_dict_strict`, whatever LeRobot's ``strict`` says) after checking them against
    the ``weights_manifest.json`` that ``save_pretrained`` writes (:func:`load_safetensors`); while it builds
    the model, :meth:`loading_pretrained` is True, so a constructor can skip work the checkpoint's weights
    replace (e.g. dataset statistics, initialising from another run)."""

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

        state = load_safetensors(model_file, device=resolve_safetensors_device(map_location))
        load_state_dict_strict(model, state, f"{getattr(cls, 'name', cls.__name__)} checkpoint {model_file}")
        return model

    def _save_pretrained(self, save_directory: Any, *args: Any, **kwargs: Any) -> None:
        """LeRobot's save, plus the sha256 of the weights (``weights_manifest.json``), checked on load."""
        super()._save_pretrained(save_directory, *args, **kwargs)
        write_weights_manifest(save_directory)