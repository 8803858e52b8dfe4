"""``safety_shield``: a nominal LeRobot policy behind a world-model shield (MPS or least-restrictive HJ).

Per control step (batch of ``B`` envs, env units in and out):

1. check the observation: every key the nominal and the world model read is present, a float32 tensor of
   the configured shape, finite, and inside the world model's training envelope (the saved dataset
   statistics' per-channel ``[min, max]`` widened by ``envelope_margin`` times its width);
2. at a world-model step, update the world model's filtered latent with this observation (see below);
3. ``mps``: where an env has no certified actions queued, take the nominal's whole predicted chunk, roll
   it through the world model (its actions at world-model steps) and queue its first ``n_execute``
   actions iff ``max_k p_fail < eps``;
   ``least_restrictive``: filter the nominal's next action with ``Q(z, a_nom) > q_eps``; a nominal action
   outside the training actions' envelope is a fault like a NaN;
4. execute a queued / certified action, or the fallback.

**Frame skip.** A world model with ``frame_skip = k`` (:attr:`LatentWorldModel.frame_skip`; the shield's
``action_stride`` is it) takes one step per ``k`` env steps, so the shield filters only every ``k``-th env
step, counted from the first step of an episode (or of a fresh latent after a fault). The previous action
fed to the filter is the **first** env action executed after the last filtered observation, ``a_t`` for the
step ``o_t -> o_{t+k}``: the world model's training windows take frames and actions at the same offsets
``k * i``, so ``a_t`` is the one action of a world-model step it was trained on and ``a_{t+1} .. a_{t+k-1}``
are never seen (the "every other action" convention for ``k = 2``). A chunk proposed at a world-model step
is imagined under its every ``k``-th action; one proposed ``p`` env steps later (``0 < p < k``: the queue
ran out or the fallback acted) is imagined from the last filtered latent under the executed ``a_t``, then
the chunk's actions at the coming world-model steps (indices ``k - p, 2k - p, ...``), so every imagined
latent sits on the model's clock. ``k = 1`` (the RSSM) filters and imagines every step.

**Fails closed**: a missing modality, a NaN, a shape mismatch, an empty chunk or any exception inside the
nominal, the world model or the filter makes the shield execute the fallback (and, if even the fallback
cannot be computed, the all-zero action), drop its queued actions and its latent, and log why. Every
step's decision (intervened, reason, ``max_p_fail`` / ``Q``, and ``margin``: the learned failure margin ``l(z)`` of
the latent it decided on, NaN after a fault) is in :attr:`SafetyShieldPolicy.last_decision`
and appended to :attr:`SafetyShieldPolicy.decision_log` (cleared by ``reset()``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import FeatureType
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor

from lerobot_safety.checkpoints import CheckpointIntegrityError, sha256_file
from lerobot_safety.shields.mps import chunk_max_failure_probability, mps_verdict
from lerobot_safety.shields.nominal import NominalChunker, load_policy_strict
from lerobot_safety.world_models.base import is_wm_step
from lerobot_safety.world_models.loading import load_world_model

from .configuration_safety_shield import SafetyShieldConfig, check_eps

logger = logging.getLogger(__name__)

NOMINAL_DIR, WORLD_MODEL_DIR, HJ_DIR, HJ_FILE = "nominal", "world_model", "hj_filter", "hj.safetensors"
CONFIG_NAME = "config.json"
RECORD_FORMAT = "lerobot_safety.shield/1"
PART_FIELDS = ("nominal_path", "world_model_path", "hj_path")


class ShieldRecordError(ValueError):
    """A saved shield's config or parts differ from what was recorded when it was saved or calibrated."""


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def part_file(folder: Path, rel: str, what: str) -> Path:
    """``folder / rel`` (``rel`` relative, or absolute), refusing anything that resolves outside ``folder``."""
    path = Path(rel) if Path(rel).is_absolute() else folder / rel
    if not path.resolve().is_relative_to(folder.resolve()):
        raise ShieldRecordError(f"{what} {rel!r} of the shield {folder} resolves outside the shield folder: "
                                "a saved shield only loads its own parts")
    return path


def _part_files(folder: Path, config: dict) -> dict[str, str]:
    """sha256 of every file of the shield's parts and of its top-level processors, by relative path."""
    paths = [part_file(folder, config[f], f) for f in PART_FIELDS if config.get(f) is not None]
    paths += [p for p in folder.iterdir() if p.is_file() and p.name.startswith("policy_")]
    files = [q for p in paths for q in (sorted(p.rglob("*")) if p.is_dir() else [p]) if q.is_file()]
    return {f.relative_to(folder).as_posix(): sha256_file(f) for f in files}


def shield_record(folder: str | Path, config: dict) -> dict:
    """The record a saved shield carries in ``config["record"]`` (see ``configuration_safety_shield``)."""
    config = {k: v for k, v in config.items() if k != "record"}
    calibration = config.get("calibration") or None
    files = _part_files(Path(folder), config)
    return {
        "format": RECORD_FORMAT,
        "eps": config["eps"],
        "calibration": None if calibration is None else {k: calibration.get(k) for k in ("alpha", "n", "k", "q")},
        "files": files,
        "checksum": _digest({"config": config, "files": files}),
    }


def write_sealed_config(folder: str | Path, config: dict) -> None:
    """Write ``config`` with its record as ``folder/config.json``, atomically."""
    folder = Path(folder)
    sealed = {**config, "record": shield_record(folder, config)}
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{CONFIG_NAME}.", suffix=".tmp")
    os.fchmod(fd, 0o644)  # mkstemp makes it private; the folder's other files are world-readable
    with os.fdopen(fd, "w") as f:
        json.dump(sealed, f, indent=4)
    os.replace(tmp, folder / CONFIG_NAME)


def check_shield_folder(folder: str | Path) -> dict:
    """The raw ``config.json`` of a saved shield, after checking it against its record (raises on any mismatch)."""
    folder = Path(folder)
    file = folder / CONFIG_NAME
    try:
        raw = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ShieldRecordError(f"{file} cannot be read: {err}") from err
    if "eps" not in raw:
        raise ShieldRecordError(f"{file} has no eps: a shield never runs with a default threshold")
    check_eps(raw["eps"])
    record = raw.get("record")
    if not isinstance(record, dict) or record.get("format") != RECORD_FORMAT:
        raise ShieldRecordError(f"{file} carries no shield record (saved by an older version or assembled by "
                                "hand): assemble it again with `lerobot-safety shield` (and calibrate it)")
    if record.get("eps") != raw["eps"]:
        raise ShieldRecordError(f"{file} has eps = {raw['eps']!r}, but the shield was saved / calibrated with "
                                f"eps = {record.get('eps')!r}: config.json was edited")
    config = {k: v for k, v in raw.items() if k != "record"}
    for rel, sha in record.get("files", {}).items():
        path = part_file(folder, rel, "part file")
        if not path.is_file():
            raise FileNotFoundError(f"the shield folder {folder} lacks {path}: it is not self-contained")
        if sha256_file(path) != sha:
            raise CheckpointIntegrityError(f"{path} does not match the sha256 recorded when the shield was saved: "
                                           "the part was modified or damaged")
    if _digest({"config": config, "files": record.get("files", {})}) != record.get("checksum"):
        raise ShieldRecordError(f"{file} differs from the configuration the shield was saved / calibrated with "
                                "(its checksum does not match): config.json was edited")
    return raw


class ShieldInputError(ValueError):
    """The observation cannot be checked by the shield (missing modality, NaN, wrong shape or dtype, a value
    outside the world model's training envelope)."""


class NominalFaultError(ValueError):
    """The nominal policy's output cannot be certified (NaN, malformed, outside the training actions' envelope)."""


def training_envelope(stats: dict, keys, margin: float | None) -> dict[str, tuple[Tensor, Tensor]]:
    """``{key: (low, high)}``: the training data's per-channel ``[min, max]`` widened by ``margin`` times its
    width (at least 1e-3), for every key of ``keys`` the statistics cover; ``margin=None``: no envelope."""
    out: dict[str, tuple[Tensor, Tensor]] = {}
    if margin is None:
        return out
    for key in keys:
        entry = (stats or {}).get(key) or {}
        if "min" not in entry or "max" not in entry:
            continue
        lo = torch.as_tensor(entry["min"], dtype=torch.float32).cpu()
        hi = torch.as_tensor(entry["max"], dtype=torch.float32).cpu()
        width = (hi - lo).clamp_min(1e-3)
        out[key] = (lo - margin * width, hi + margin * width)
    return out


def check_envelope(key: str, value: Tensor, envelope: tuple[Tensor, Tensor], what: str,
                   error: type[ValueError] = ShieldInputError, names=None, max_listed: int = 4) -> None:
    """Raise ``error`` when ``value [B, ...]`` leaves ``envelope``, naming ``key`` and every offending channel
    (an element of the envelope's bounds: ``names[c]`` if given, else ``key[c]``) with its most extreme value,
    the envs it occurred in and the allowed range (the first ``max_listed`` channels)."""
    lo, hi = (b.to(value.device) for b in envelope)
    outside = (value < lo) | (value > hi)
    if not outside.any():
        return
    shape = torch.broadcast_shapes(value.shape, lo.shape)
    channel = torch.arange(lo.numel(), device=value.device).reshape(lo.shape).expand(shape)
    excess = torch.maximum(lo - value, value - hi).expand(shape)
    lo_b, hi_b, v_b, out_b = lo.expand(shape), hi.expand(shape), value.expand(shape), outside.expand(shape)
    channels = sorted(set(channel[out_b].tolist()))
    parts = []
    for c in channels[:max_listed]:
        mask = out_b & (channel == c)
        k = int(torch.argmax(torch.where(mask, excess, torch.full_like(excess, -float("inf")))))
        envs = sorted(set(torch.nonzero(mask)[:, 0].tolist())) if value.dim() > 1 else [0]
        name = names[c] if names is not None and c < len(names) else f"{key}[{c}]"
        parts.append(f"{name} = {float(v_b.flatten()[k]):.4g} (envs {envs}) outside [{float(lo_b.flatten()[k]):.4g}, "
                     f"{float(hi_b.flatten()[k]):.4g}]")
    more = f" and {len(channels) - max_listed} more channel(s)" if len(channels) > max_listed else ""
    raise error(
        f"{what} {key} outside the range the world model was trained on: {'; '.join(parts)}{more}"
        " (allowed: training min/max widened by envelope_margin)"
    )


class SafetyShieldPolicy(PreTrainedPolicy):
    config_class = SafetyShieldConfig
    name = "safety_shield"
    loads_strictly = True  # from_pretrained loads every part with load_policy_strict

    def __init__(self, config: SafetyShieldConfig, **kwargs: Any):
        super().__init__(config)
        config.validate_features()
        self.config = config
        device = config.device or "cpu"
        self.nominal, self.nominal_pre, self.nominal_post = load_policy_strict(config.nominal_path, device)
        self.wm = load_world_model(config.world_model_path, device)  # the world-model protocol + processors
        self.world_model, self.wm_pre, self.wm_post = self.wm.policy, self.wm.preprocessor, self.wm.postprocessor
        self.chunker = NominalChunker(self.nominal)
        self._wm_normalizer = self.wm.action_normalizer()
        self.hj = self.hj_policy = None
        if config.hj_path is not None:
            self._load_hj(Path(config.hj_path), device)
        self._check_compatible()
        self.frame_skip = config.resolve_action_stride(int(self.wm.model.frame_skip))
        self.action_dim = int(self.wm.action_feature.shape[0])
        stats = self._wm_normalizer.stats
        self._envelope = training_envelope(stats, self.required_inputs, config.envelope_margin)
        self._action_envelope = training_envelope(stats, [ACTION], config.envelope_margin).get(ACTION)
        # Features of the wrapped policy, as lerobot-eval / make_policy expect them.
        config.input_features = {**self.wm.input_features, **self.nominal.config.input_features}
        config.output_features = dict(self.nominal.config.output_features)
        self.decision_log: list[dict[str, Any]] = []
        self.last_decision: dict[str, Any] | None = None
        self.reset()

    # ------------------------------------------------------------------ assembly / checks
    def _load_hj(self, path: Path, device: str) -> None:
        """An ``hj_filter`` pretrained folder (trained on this shield's world model) or an HJ safetensors file."""
        from lerobot_safety.hj.filter import HJSafetyFilter

        if not path.is_dir():
            self.hj = HJSafetyFilter.from_file(path, device=device, eps=self.config.q_eps)
            return
        self.hj_policy, self.hj_pre, self.hj_post = load_policy_strict(path, device)
        if not hasattr(self.hj_policy, "networks"):
            raise TypeError(f"{path} is a {self.hj_policy.name!r} policy, not an hj_filter")
        ours, theirs = self.world_model.state_dict(), self.hj_policy.world_model.state_dict()
        if ours.keys() != theirs.keys() or any(not torch.equal(ours[k], theirs[k]) for k in ours):
            raise ValueError(f"the HJ filter {path} was trained on another world model than {self.config.world_model_path}")
        self.hj = HJSafetyFilter(self.hj_policy.networks, eps=self.config.q_eps)

    def _check_compatible(self) -> None:
        nom = self.nominal.config.output_features.get(ACTION)
        wm = self.world_model.config.output_features.get(ACTION)
        if nom is None or wm is None or tuple(nom.shape) != tuple(wm.shape):
            raise ValueError(f"nominal action {nom} and world-model action {wm} differ")
        if self.hj is not None:
            feat_dim = self.wm.model.latent_dim
            if self.hj.latent_dim != feat_dim or self.hj.action_dim != int(wm.shape[0]):
                raise ValueError(
                    f"HJ filter expects latents of {self.hj.latent_dim} and actions of {self.hj.action_dim}; "
                    f"the world model has {feat_dim} and {int(wm.shape[0])}"
                )

    @property
    def required_inputs(self) -> dict[str, tuple[int, ...]]:
        feats = {**self.wm.input_features, **self.nominal.config.input_features}
        return {k: tuple(ft.shape) for k, ft in feats.items() if ft.type is not FeatureType.ACTION}

    def _check_observation(self, batch: dict[str, Tensor]) -> int:
        sizes = set()
        for key, shape in self.required_inputs.items():
            if key not in batch:
                raise ShieldInputError(f"missing modality {key}")
            value = batch[key]
            if not isinstance(value, Tensor) or tuple(value.shape[1:]) != shape:
                got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise ShieldInputError(f"shape mismatch for {key}: got {got}, expected [B, {', '.join(map(str, shape))}]")
            if value.dtype != torch.float32:
                raise ShieldInputError(f"{key} has dtype {value.dtype}, expected torch.float32 (LeRobot's "
                                       "preprocessed observations: images in [0, 1], states in env units)")
            if not torch.isfinite(value).all():
                raise ShieldInputError(f"non-finite values in {key}")
            if key in self._envelope:
                check_envelope(key, value, self._envelope[key], "observation",
                               names=(self.config.channel_names or {}).get(key))
            sizes.add(value.shape[0])
        if len(sizes) != 1:
            raise ShieldInputError(f"inconsistent batch sizes {sorted(sizes)}")
        return sizes.pop()

    # ------------------------------------------------------------------ action spaces
    def _to_wm(self, action_env: Tensor) -> Tensor:
        """Env units -> the world model's normalised action space ([..., A]), with its own normaliser."""
        return self._wm_normalizer._normalize_action(action_env.to(self.config.device), inverse=False)

    def _from_wm(self, action_wm: Tensor) -> Tensor:
        return self.wm_post(action_wm)

    def _fallback(self, batch_size: int, features: Tensor | None) -> tuple[Tensor, str | None]:
        """Fallback actions in env units and, if it had to degrade to zeros, why."""
        zeros = torch.zeros(batch_size, self.action_dim)
        mode = self.config.fallback
        if mode == "zero":
            return zeros, None
        if mode == "hold":
            last = self._last_action
            return (last.clone(), None) if last is not None and last.shape[0] == batch_size else (zeros, "no previous action to hold")
        if features is None or not torch.isfinite(features).all():
            return zeros, "no usable latent for the HJ fallback actor"
        try:
            return self._from_wm(self.hj.fallback(features)).cpu(), None
        except Exception as err:  # fail closed
            return zeros, f"HJ fallback failed: {type(err).__name__}: {err}"

    # ------------------------------------------------------------------ LeRobot API
    def reset(self) -> None:
        self._latent: Tensor | None = None  # the world model's filtered latent [B, D]
        self.chunker.reset()
        self._queue: Tensor | None = None  # [B, n_execute, A] certified env-unit actions
        self._queue_len: Tensor | None = None  # [B] actions left in the queue
        self._queue_fill: Tensor | None = None  # [B] actions queued at the last acceptance
        self._since_wm: int | None = None  # env steps since the last filtered (world-model) step
        self._wm_action: Tensor | None = None  # [B, A] normalised: the first action executed since then
        self._last_action: Tensor | None = None
        self._step = 0
        self.decision_log = []
        self.last_decision = None

    def get_optim_params(self) -> dict:
        return self.parameters()

    def forward(self, batch):
        raise RuntimeError("safety_shield assembles pretrained models; train the nominal and the world model instead")

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        return self.select_action(batch)[:, None]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        batch_size = next((v.shape[0] for v in batch.values() if isinstance(v, Tensor) and v.dim() > 0), 1)
        info: dict[str, Any] = {"step": self._step}
        try:
            batch_size = self._check_observation(batch)
            action, info = self._decide(batch, batch_size, info)
        except Exception as err:  # fail closed: fallback for every env, forget latent and queue
            kind = ("invalid observation" if isinstance(err, ShieldInputError)
                    else "nominal fault" if isinstance(err, NominalFaultError) else "internal error")
            reason = f"{kind}: {type(err).__name__ + ': ' if kind == 'internal error' else ''}{err}"
            logger.warning("safety_shield: %s -> fallback", reason)
            features = None
            action, degraded = self._fallback(batch_size, features)
            info.update(intervened=[True] * batch_size, reason=[reason + (f" ({degraded})" if degraded else "")] * batch_size,
                        max_p_fail=[float("nan")] * batch_size, q_value=[float("nan")] * batch_size,
                        margin=info.get("margin") or [float("nan")] * batch_size)  # kept if the latent was fine
            self._latent = None
            self.chunker.reset()
            self._queue = self._queue_len = self._queue_fill = None
            self._since_wm = self._wm_action = None
        else:
            if self._since_wm == 0:  # the action of this world-model step (see the module docstring)
                self._wm_action = self._to_wm(action)
            self._since_wm += 1
        self._last_action = action.detach().cpu()
        self._step += 1
        self.last_decision = info
        self.decision_log.append(info)
        return action.to(self.config.device)

    # ------------------------------------------------------------------ the decision itself
    def _decide(self, batch: dict[str, Tensor], batch_size: int, info: dict[str, Any]) -> tuple[Tensor, dict]:
        wm_in = self.wm_pre(dict(batch))
        nom_in = self.nominal_pre(dict(batch))
        if self._latent is None or is_wm_step(self._since_wm, self.frame_skip):
            self._latent = self.wm.model.filter_step(self._latent, self.wm.model.observations(wm_in),
                                                     self._wm_action)
            self._since_wm, self._wm_action = 0, None
        latent = self._latent
        info["wm_step"] = self._since_wm == 0
        info["margin"] = self._margin(latent, batch_size)
        if self.config.mode == "least_restrictive":
            return self._decide_least_restrictive(nom_in, latent, batch_size, info)
        return self._decide_mps(nom_in, latent, batch_size, info)

    def _margin(self, latent: Tensor, batch_size: int) -> list[float]:
        """The learned failure margin ``l(z)`` of the latent this step decides on (unsafe iff ``< 0``), per env,
        for the decision record only (NaN where it cannot be computed: it never decides anything)."""
        try:
            margin = self.wm.model.margin(latent).reshape(-1).float().cpu()
        except Exception as err:  # recording only: the decision itself does not depend on it
            logger.warning("safety_shield: the margin of the latent could not be computed (%s)", err)
            return [float("nan")] * batch_size
        return margin.tolist() if margin.numel() == batch_size else [float("nan")] * batch_size

    def _decide_mps(self, nom_in, latent, batch_size: int, info: dict) -> tuple[Tensor, dict]:
        cfg = self.config
        self.chunker.observe(nom_in)
        if self._queue is None or self._queue.shape[0] != batch_size:
            self._queue = torch.zeros(batch_size, cfg.n_execute, self.action_dim)
            self._queue_len = torch.zeros(batch_size, dtype=torch.long)
            self._queue_fill = torch.zeros(batch_size, dtype=torch.long)
        replan = self._queue_len == 0
        max_p = torch.full((batch_size,), float("nan"))
        reasons = ["queued"] * batch_size
        if replan.any():
            chunk_env = self.nominal_post(self.chunker.chunk(nom_in)).cpu()
            if chunk_env.dim() != 3 or chunk_env.shape[1] == 0 or chunk_env.shape[0] != batch_size:
                raise NominalFaultError(f"empty or malformed nominal chunk {tuple(chunk_env.shape)}")
            if not torch.isfinite(chunk_env).all():
                raise NominalFaultError("the nominal chunk contains NaN/inf")
            if chunk_env.shape[-1] != self.action_dim:
                raise NominalFaultError(f"the nominal chunk has actions of size {chunk_env.shape[-1]}, "
                                        f"expected {self.action_dim}")
            if self._action_envelope is not None:
                check_envelope(ACTION, chunk_env, self._action_envelope, "nominal", NominalFaultError,
                               names=(cfg.channel_names or {}).get(ACTION))
            scores = chunk_max_failure_probability(
                self.wm.model, latent, self._to_wm(chunk_env), cfg.p_fail_temperature,
                self.frame_skip, cfg.rollout_horizon, phase=self._since_wm, executed=self._wm_action,
            ).cpu()
            verdict = mps_verdict(scores, check_eps(cfg.eps) if cfg.enabled else 1.0)  # never eps >= 1 enabled
            n = min(cfg.n_execute, chunk_env.shape[1])
            for b in torch.nonzero(replan).flatten().tolist():
                max_p[b] = verdict.max_p_fail[b]
                if bool(verdict.accepted[b]):
                    self._queue[b, :n] = chunk_env[b, :n]
                    self._queue_len[b] = self._queue_fill[b] = n
                    reasons[b] = "accepted"
                else:
                    p = float(verdict.max_p_fail[b])
                    reasons[b] = (f"max_p_fail {p:.3f} >= eps {cfg.eps:.3f}" if math.isfinite(p) else
                                  "non-finite predicted failure probability (the world-model rollout is NaN/inf)")
        have = self._queue_len > 0
        fallback, degraded = self._fallback(batch_size, latent) if (~have).any() else (None, None)
        action = torch.empty(batch_size, self.action_dim)
        for b in range(batch_size):
            if have[b]:
                action[b] = self._queue[b, self._queue_fill[b] - self._queue_len[b]]
                self._queue_len[b] -= 1
            else:
                action[b] = fallback[b]
                if degraded:
                    reasons[b] += f" ({degraded})"
        info.update(intervened=(~have).tolist(), reason=reasons, replanned=replan.tolist(),
                    max_p_fail=max_p.tolist())
        return action, info

    def _decide_least_restrictive(self, nom_in, features, batch_size: int, info: dict) -> tuple[Tensor, dict]:
        nominal_env = self.nominal_post(self.nominal.select_action(nom_in)).cpu()
        if nominal_env.shape != (batch_size, self.action_dim) or not torch.isfinite(nominal_env).all():
            raise NominalFaultError(f"malformed nominal action {tuple(nominal_env.shape)} (expected [{batch_size}, "
                                    f"{self.action_dim}], finite)")
        if self._action_envelope is not None:
            check_envelope(ACTION, nominal_env, self._action_envelope, "nominal", NominalFaultError,
                           names=(self.config.channel_names or {}).get(ACTION))
        decision = self.hj.decide(features, self._to_wm(nominal_env), self.config.q_eps)
        action = torch.where(decision.intervened[:, None].cpu(), self._from_wm(decision.action).cpu(), nominal_env)
        info.update(intervened=decision.intervened.tolist(), reason=[str(r) for r in decision.reason],
                    q_value=decision.q_value.tolist())
        return action, info

    # ------------------------------------------------------------------ one self-contained folder
    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """Sub-models in sub-folders (each with its processors); the shield's own config at the top."""
        save_directory = Path(save_directory)
        parts = [(NOMINAL_DIR, self.nominal, self.nominal_pre, self.nominal_post),
                 (WORLD_MODEL_DIR, self.world_model, self.wm_pre, self.wm_post)]
        if self.hj_policy is not None:
            parts.append((HJ_DIR, self.hj_policy, self.hj_pre, self.hj_post))
        for sub, policy, pre, post in parts:
            target = save_directory / sub
            policy.save_pretrained(target)
            pre.save_pretrained(target)
            post.save_pretrained(target)
        cfg = self.config
        hj_saved = None
        if self.hj_policy is not None:
            hj_saved = HJ_DIR
        elif cfg.hj_path is not None:
            hj_saved = HJ_FILE
            if Path(cfg.hj_path).resolve() != (save_directory / HJ_FILE).resolve():
                shutil.copyfile(cfg.hj_path, save_directory / HJ_FILE)
        saved = SafetyShieldConfig(**{**{f: getattr(cfg, f) for f in cfg.__dataclass_fields__},
                                      "nominal_path": NOMINAL_DIR, "world_model_path": WORLD_MODEL_DIR,
                                      "hj_path": hj_saved, "record": None})
        saved._save_pretrained(save_directory)
        from .processor_safety_shield import make_safety_shield_pre_post_processors

        for pipeline in make_safety_shield_pre_post_processors(saved):
            pipeline.save_pretrained(save_directory)
        # seal it: the record of eps, calibration and the checksums of every part (checked on load)
        write_sealed_config(save_directory, json.loads((save_directory / CONFIG_NAME).read_text()))

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: SafetyShieldConfig | None = None,
                        **kwargs: Any) -> SafetyShieldPolicy:
        folder = Path(pretrained_name_or_path)
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder} is not a saved safety_shield folder")
        raw = check_shield_folder(folder)
        config = config or PreTrainedConfig.from_pretrained(folder)
        if config.eps != raw["eps"]:
            logger.warning("safety_shield: eps %s overrides the saved eps %s of %s", config.eps, raw["eps"], folder)
        for attr in PART_FIELDS:
            value = getattr(config, attr)
            if value is not None:
                setattr(config, attr, str(part_file(folder, value, attr)))
        missing = [p for p in (config.nominal_path, config.world_model_path) if not Path(p).is_dir()]
        if config.hj_path is not None and not Path(config.hj_path).exists():
            missing.append(config.hj_path)
        if missing:
            raise FileNotFoundError(f"the shield folder {folder} lacks {missing}: it is not self-contained")
        config.pretrained_path = folder
        return cls(config).eval()
