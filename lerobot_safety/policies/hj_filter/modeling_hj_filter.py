r"""``hj_filter``: the latent Hamilton-Jacobi safety critic ``Q(z, a)`` and fallback actor ``pi(z)`` as a policy.

Training (stock ``lerobot-train``; one call of :meth:`HJFilterPolicy.forward` per optimiser step)
--------------------------------------------------------------------------------------------------
The world model (a pretrained ``safety_rssm`` folder, ``config.world_model_path``) is loaded strictly,
frozen (``requires_grad=False``, kept in eval mode even when ``lerobot-train`` calls ``policy.train()``)
and only ever run under ``torch.no_grad()``: no gradient reaches it. Each ``forward(batch)``:

1. **start states**: the batch holds ``B`` uniformly sampled ``segment_len``-step dataset segments
   (``observation_delta_indices = action_delta_indices = range(5)``), already normalised by this policy's
   preprocessor, which *is* the world model's saved preprocessor (see
   :mod:`~lerobot_safety.policies.hj_filter.processor_hj_filter`). The world model filters each segment from its
   initial state (posterior mean, ``RSSM.observe``); the posterior feature ``z = concat(h, z_stoch)`` at the
   segment's last *valid* frame (frames padded past an episode's end are ignored) is the start state;
2. **imagination** (every ``imagine_every`` steps): each start state is repeated ``rollouts_per_segment``
   times and all ``B * rollouts_per_segment`` rollouts are imagined ``horizon`` steps at once on tensors
   under the online actor with exploration (:meth:`lerobot_safety.hj.HJTrainer.imagine`: Gaussian noise and
   uniformly random actions, clipped to the action box), one prior step of the world model per step;
3. the transitions ``(z, a, z', r(z), r(z'), done)`` go into the replay buffer (a ring buffer of
   ``replay_capacity`` transitions on the policy's device; it is not checkpointed and refills on resume);
4. ``hj_batch_size`` transitions are sampled and :func:`lerobot_safety.hj.hj_ddpg_loss` is returned: the
   critic MSE to the discounted safety backup plus the actor loss ``-Q(z, pi(z))`` built with the critic
   frozen, so one ``backward()`` gives each network exactly its own gradient; ``get_optim_params`` makes
   two AdamW groups (critic ``critic_lr``, actor ``actor_lr``);
5. ``lerobot-train`` then calls :meth:`update`, which Polyak-averages the target networks (``tau``).

Margin and horizon, explicitly: the reward is ``r = tanh(margin_lambda * l(z))`` with the world model's
margin head ``l``; a transition ``(z, a, z')`` is backed up with the margin **of its start state z**,
``y = (1 - gamma) r(z) + gamma min(r(z), Q_target(z', pi_target(z')))``. At the imagination horizon the
rollout is *truncated*, not terminated: the last transition bootstraps from ``Q_target(z', .)`` like every
other one (``bootstrap_at_horizon=True``; ``False`` uses ``r(z')`` instead, see :mod:`lerobot_safety.hj.losses`).

Action space: the critic and actor work in the world model's **normalised** action space. The actor's
box is the dataset's action range ``[min, max]`` (from the world model's action statistics) mapped
through the world model's action normaliser, i.e. exactly the actions the world model was trained on.

Deployment
----------
``select_action`` is the **fallback (safety) policy** ``pi(z)``: it keeps the filtered latent across control
steps (one ``RSSM.filter_step`` per world-model step with the normalised action executed since the last one;
no window is re-encoded) and forgets it in :meth:`reset`. With a world model of ``frame_skip = k`` it filters
and acts every ``k``-th call and holds that action in between (so the action of each world-model step is
the one the critic evaluated). Actions leave in normalised units and the postprocessor (the
world model's) maps them to env units. Each call records :attr:`last_decision` =
``{intervened: [True]*B, reason: ["fallback policy"]*B, q_value: Q(z, pi(z))}``. It fails closed: a
missing or non-finite observation, or an exception while filtering, yields the filter's safe default
action (zero in normalised units), a reason naming the error, and a fresh latent at the next step.
The least-restrictive filter around a nominal policy is the ``safety_shield`` policy type
(``mode=least_restrictive``), which uses :attr:`networks` and :attr:`world_model` of a saved ``hj_filter``.

Saving: ``model.safetensors`` holds the HJ networks (``networks.*``, with targets and action bounds) and the
frozen world model's weights (``world_model.*``); the world model's own folder (config + weights +
processors) is copied into ``world_model/`` and the saved config points there, so the folder is
self-contained. Loading is strict: a missing, unexpected or reshaped tensor raises. ``hj.safetensors`` (the
networks alone, :func:`lerobot_safety.hj.save_hj_networks` format) is written next to them for tools that
take an HJ file, e.g. ``safety_shield --policy.hj_path=<folder>/hj.safetensors
--policy.world_model_path=<folder>/world_model``.
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import Any

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from safetensors.torch import save_model as save_model_as_safetensor
from torch import Tensor

from lerobot_safety.checkpoints import load_safetensors, load_state_dict_strict, write_weights_manifest
from lerobot_safety.hj import (
    HJNetworks,
    HJSafetyFilter,
    HJTrainer,
    LatentDynamics,
    hj_ddpg_loss,
    save_hj_networks,
)
from lerobot_safety.shields.nominal import IncompleteCheckpointError
from lerobot_safety.world_models.base import is_wm_step, modality_key
from lerobot_safety.world_models.loading import load_world_model

from .configuration_hj_filter import WORLD_MODEL_DIR, HJFilterConfig

logger = logging.getLogger(__name__)

SAFETENSORS_NAME = "model.safetensors"
HJ_EXPORT_NAME = "hj.safetensors"  # the networks alone (lerobot_safety.hj format), next to model.safetensors
FALLBACK_REASON = "fallback policy"


class HJFilterPolicy(PreTrainedPolicy):
    """Latent HJ safety filter: critic + fallback actor (:attr:`networks`) on a frozen :attr:`world_model`."""

    config_class = HJFilterConfig
    name = "hj_filter"

    def __init__(self, config: HJFilterConfig, dataset_stats: Any = None, dataset_meta: Any = None, **kwargs: Any):
        super().__init__(config)
        config.validate_features()
        self.config = config
        device = config.device or "cpu"
        loaded = load_world_model(config.world_model_path, device)
        self.wm_pre, self.wm_post = loaded.preprocessor, loaded.postprocessor
        loaded.policy.requires_grad_(False)
        self.world_model = loaded.policy.eval()  # a frozen submodule: its weights travel in model.safetensors
        self.wm = loaded.model  # the world-model protocol (every use of the world model goes through it)
        if int(self.wm.frame_skip) != config.frame_skip:  # the segments were loaded on the saved config's clock
            raise ValueError(f"the world model {config.world_model_path} has frame_skip={self.wm.frame_skip} but its "
                             f"config.json says {config.frame_skip}")
        self.action_dim = int(loaded.action_feature.shape[0])
        self.latent_dim = int(self.wm.latent_dim)
        self._wm_normalizer = loaded.action_normalizer()
        low, high = self._normalised_action_box()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.hj_seed)
            self.networks = HJNetworks(
                self.latent_dim, self.action_dim, config.critic_hidden_dims, config.actor_hidden_dims, low, high
            )
        # The filter reads what the world model reads, and acts in its action space.
        config.input_features = dict(self.world_model.config.input_features)
        config.output_features = dict(self.world_model.config.output_features)
        config.normalization_mapping = dict(self.world_model.config.normalization_mapping)
        self._trainer: HJTrainer | None = None
        self._filter: HJSafetyFilter | None = None
        self._train_calls = 0
        self.reset()

    # ------------------------------------------------------------------ construction helpers
    def _normalised_action_box(self) -> tuple[Tensor, Tensor]:
        stats = (self._wm_normalizer.stats or {}).get(ACTION) or {}
        if "min" not in stats or "max" not in stats:
            raise ValueError("the world model's action statistics have no min/max: cannot bound the fallback actor")
        lo = torch.as_tensor(stats["min"], dtype=torch.float32).reshape(1, -1)
        hi = torch.as_tensor(stats["max"], dtype=torch.float32).reshape(1, -1)
        dev = self._wm_normalizer._tensor_stats.get(ACTION, {}).get("min", lo).device
        lo = self._wm_normalizer._normalize_action(lo.to(dev), inverse=False).reshape(-1).cpu()
        hi = self._wm_normalizer._normalize_action(hi.to(dev), inverse=False).reshape(-1).cpu()
        low, high = torch.minimum(lo, hi), torch.maximum(lo, hi)
        high = torch.maximum(high, low + 1e-3)
        return low, high

    @property
    def filter(self) -> HJSafetyFilter:
        """An :class:`HJSafetyFilter` on :attr:`networks` (shared weights; fail-closed fallback/decide)."""
        if self._filter is None:
            self._filter = HJSafetyFilter(self.networks, eps=self.config.q_eps)
        return self._filter

    @property
    def trainer(self) -> HJTrainer:
        """The imagination + replay machinery of :class:`lerobot_safety.hj.HJTrainer` on :attr:`networks`.

        Only its ``imagine``/``buffer``/``generator`` are used; ``lerobot-train``'s optimiser trains the
        networks (the trainer's own optimisers are never stepped)."""
        if self._trainer is None:
            dynamics = LatentDynamics.from_world_model(
                self.wm, self.networks.action_low.detach().cpu(), self.networks.action_high.detach().cpu(),
                sample=self.config.sample_imagination,
            )

            def no_sampling(_n: int) -> Tensor:
                raise RuntimeError("hj_filter imagines from the filtered dataset segments of each batch")

            cfg = self.config.hj_config()
            cfg.device = str(self.networks.action_low.device)
            self._trainer = HJTrainer(dynamics, no_sampling, cfg, networks=self.networks)
        return self._trainer

    # ------------------------------------------------------------------ training
    def train(self, mode: bool = True) -> HJFilterPolicy:
        super().train(mode)
        self.world_model.eval()  # frozen: deterministic filtering, never in training mode
        return self

    def get_optim_params(self) -> list[dict[str, Any]]:
        """Two AdamW groups: critic (``critic_lr``) and actor (``actor_lr``); targets and world model excluded."""
        return [
            {"params": list(self.networks.critic.parameters()), "lr": self.config.critic_lr},
            {"params": list(self.networks.actor.parameters()), "lr": self.config.actor_lr},
        ]

    @torch.no_grad()
    def start_states(self, batch: dict[str, Tensor]) -> Tensor:
        """Posterior features ``[B', D]`` at the last valid frame of each segment (finite rows only)."""
        wm = self.wm
        obs = wm.observations(batch)
        actions = batch[ACTION]
        if actions.dim() != 3:
            raise ValueError(
                f"expected action segments [B, T, A] (segment_len={self.config.segment_len}), got "
                f"{tuple(actions.shape)}: train with lerobot-train, which loads segments via the delta indices"
            )
        b, t = actions.shape[:2]
        pad = torch.zeros(b, t, dtype=torch.bool, device=actions.device)
        for key in [*(modality_key(m) for m in wm.input_modalities), ACTION]:
            flag = batch.get(f"{key}_is_pad")
            if flag is not None:
                pad |= flag.reshape(b, t).to(device=actions.device, dtype=torch.bool)
        last = ((~pad).sum(1) - 1).clamp_min(0)
        feats = wm.filter(obs, actions)[torch.arange(b, device=actions.device), last]
        return feats[torch.isfinite(feats).all(-1)]

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict[str, float]]:
        """Filter segments -> imagine -> replay -> :func:`hj_ddpg_loss` (see the module docstring)."""
        if reduction != "mean":
            raise NotImplementedError("hj_filter trains on replayed imagined transitions; no per-sample loss")
        cfg = self.config
        trainer = self.trainer
        log: dict[str, float] = {}
        if self._train_calls % cfg.imagine_every == 0 or len(trainer.buffer) == 0:
            start = self.start_states(batch)
            if start.shape[0] == 0:
                raise RuntimeError("no finite start state in this batch")
            start = start.repeat_interleave(cfg.rollouts_per_segment, 0)
            self.world_model.eval()
            transitions, dropped = trainer.imagine(start)
            trainer.buffer.add(transitions)
            log["imagined_rollouts"] = float(start.shape[0])
            log["dropped_nonfinite"] = float(dropped)
            if transitions.num_transitions:
                log["frac_imagined_unsafe"] = float((transitions.r < 0).float().mean())
            if trainer.stops_at_episode_ends:
                log["imagined_episode_ends"] = float(transitions.terminal.sum())
        self._train_calls += 1
        replay = trainer.buffer.sample(cfg.hj_batch_size, trainer.generator)
        loss, metrics = hj_ddpg_loss(self.networks, replay, cfg.gamma, cfg.bootstrap_at_horizon)
        log.update({k: float(v) for k, v in metrics.items()})
        log["buffer_size"] = float(len(trainer.buffer))
        return loss, log

    def update(self) -> None:
        """Called by ``lerobot-train`` after every optimiser step: Polyak-average the target networks."""
        self.networks.update_targets(self.config.tau)

    # ------------------------------------------------------------------ deployment: the fallback policy
    def reset(self) -> None:
        """Forget the filtered latent and the previous action (call at every env reset)."""
        self._latent: Tensor | None = None  # the filtered latent [B, D]
        self._prev_action: Tensor | None = None
        self._held: Tensor | None = None  # the action of the last world-model step (held until the next)
        self._held_q: list[float] = []
        self._since_wm = 0  # calls since the last world-model step
        self.last_decision: dict[str, Any] | None = None

    def _check_observation(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        obs = self.wm.observations(batch)
        sizes = set()
        for m, x in obs.items():
            if not isinstance(x, Tensor):
                raise ValueError(f"modality {m!r} is not a tensor")
            if not torch.isfinite(x).all():
                raise ValueError(f"non-finite values in modality {m!r}")
            sizes.add(int(x.shape[0]))
        if len(sizes) != 1:
            raise ValueError(f"inconsistent batch sizes {sorted(sizes)}")
        return obs

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """Fallback action ``pi(z)`` ``[B, A]`` (normalised units) from the online filtered latent."""
        batch_size = next((int(v.shape[0]) for v in batch.values() if isinstance(v, Tensor) and v.dim() > 0), 1)
        device = self.networks.action_low.device
        reason = FALLBACK_REASON
        z = None
        try:
            obs = self._check_observation(batch)
            batch_size = next(iter(obs.values())).shape[0]
            if self._latent is not None and self._latent.shape[0] != batch_size:
                self.reset()
            if self._latent is not None and self._held is not None and not is_wm_step(self._since_wm, self.wm.frame_skip):
                self._since_wm += 1  # between world-model steps: hold the action of the last one
                self.last_decision = {"intervened": [True] * batch_size, "reason": [f"{reason} (held)"] * batch_size,
                                      "q_value": list(self._held_q)}
                return self._held.clone()
            prev = self._prev_action if self._latent is not None else None
            self._latent = self.wm.filter_step(self._latent, obs, prev)
            z = self._latent.to(device)
        except Exception as err:  # fail closed: safe default now, fresh latent next step
            reason = f"{FALLBACK_REASON} (safe default: {type(err).__name__}: {err})"
            logger.warning("hj_filter: %s", reason)
            self._latent = None
        if z is not None:
            action = self.filter.fallback(z)
            q = self.networks.critic(z, action) if torch.isfinite(action).all() else None
            q_values = q.tolist() if q is not None else [float("nan")] * batch_size
        else:
            action = self.filter.safe_default.expand(batch_size, -1).clone()
            q_values = [float("nan")] * batch_size
        self._prev_action = action if self._latent is not None else None
        self._held = action.clone() if self._latent is not None else None
        self._held_q, self._since_wm = [float(v) for v in q_values], 1
        self.last_decision = {
            "intervened": [True] * batch_size,
            "reason": [reason] * batch_size,
            "q_value": [float(v) for v in q_values],
        }
        return action

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        return self.select_action(batch)[:, None]

    # ------------------------------------------------------------------ save / load (self-contained, strict)
    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        save_directory = Path(save_directory)
        wm_dir = save_directory / WORLD_MODEL_DIR
        if Path(self.config.world_model_path).resolve() != wm_dir.resolve():
            self.world_model.save_pretrained(wm_dir)
            self.wm_pre.save_pretrained(wm_dir)
            self.wm_post.save_pretrained(wm_dir)
        saved = copy.copy(self.config)
        saved.world_model_path = WORLD_MODEL_DIR  # relative: resolved against the folder at load time
        saved._save_pretrained(save_directory)
        save_model_as_safetensor(self, str(save_directory / SAFETENSORS_NAME))
        # The networks alone in lerobot_safety.hj's checkpoint format, for tools that take an HJ file
        # (e.g. safety_shield's hj_path); derived from the same state, written at the same time.
        save_hj_networks(self.networks, save_directory / HJ_EXPORT_NAME, self.config.hj_config())
        write_weights_manifest(save_directory)  # sha256 of both weights files, checked on load

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *args: Any, config: HJFilterConfig | None = None,
                        **kwargs: Any) -> HJFilterPolicy:
        folder = Path(pretrained_name_or_path)
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder} is not a saved hj_filter folder")
        if not (folder / SAFETENSORS_NAME).is_file():
            raise IncompleteCheckpointError(f"{folder / SAFETENSORS_NAME} is missing: refusing random weights")
        config = config or PreTrainedConfig.from_pretrained(folder)
        wm = config.world_model_path
        if wm is None:
            raise ValueError(f"{folder}/config.json has no world_model_path")
        if not Path(wm).is_absolute() and (folder / wm).is_dir():
            config.world_model_path = str(folder / wm)
        if not Path(config.world_model_path).is_dir():
            raise FileNotFoundError(f"the world model {config.world_model_path} of {folder} is missing")
        return super().from_pretrained(folder, *args, config=config, **kwargs)

    @classmethod
    def _load_as_safetensor(cls, model: HJFilterPolicy, model_file: str, map_location: str, strict: bool):
        """Strict whatever ``strict`` says (LeRobot passes ``strict=False``)."""
        state = load_safetensors(model_file, device=str(map_location) if map_location else "cpu")
        load_state_dict_strict(model, state, f"hj_filter checkpoint {model_file}")
        return model
