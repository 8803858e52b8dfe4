"""Imagined transitions and the on-device ring buffer the DDPG updates sample from."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["ReplayBuffer", "Transitions"]


class Transitions(NamedTuple):
    """A batch of imagined transitions (all leading dims ``[M]``).

    ``r = r(z)`` is the margin reward of the start state (the one the backup uses), ``r_next = r(z')``,
    ``done`` is ``True`` for the last transition of an imagined rollout (the horizon), ``terminal`` where the
    world model predicts that the env ends the episode with this step (its continuation head; ``None``: never).
    """

    z: Tensor
    a: Tensor
    z_next: Tensor
    r: Tensor
    r_next: Tensor
    done: Tensor
    terminal: Tensor | None = None

    @property
    def num_transitions(self) -> int:
        """``M`` (``len()`` of a NamedTuple is its number of fields, so it is not overridden)."""
        return int(self.z.shape[0])

    def index(self, idx: Tensor) -> Transitions:
        return Transitions(*(None if t is None else t[idx] for t in self))


class ReplayBuffer:
    """Fixed-capacity ring buffer of :class:`Transitions` stored as preallocated tensors on ``device``."""

    def __init__(self, capacity: int, latent_dim: int, action_dim: int, device: torch.device | str = "cpu"):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1; got {capacity}")
        self.capacity = int(capacity)
        self.device = torch.device(device)
        kw = {"device": self.device}
        self._data = Transitions(
            z=torch.zeros(capacity, latent_dim, **kw),
            a=torch.zeros(capacity, action_dim, **kw),
            z_next=torch.zeros(capacity, latent_dim, **kw),
            r=torch.zeros(capacity, **kw),
            r_next=torch.zeros(capacity, **kw),
            done=torch.zeros(capacity, dtype=torch.bool, **kw),
            terminal=torch.zeros(capacity, dtype=torch.bool, **kw),
        )
        self._ptr = 0
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def add(self, batch: Transitions) -> None:
        """Append ``M`` transitions over the oldest ones (only the newest ``capacity`` if ``M`` is more)."""
        m = batch.num_transitions
        if m == 0:
            return
        if m > self.capacity:
            batch = batch.index(torch.arange(m - self.capacity, m, device=batch.z.device))
            m = self.capacity
        idx = (self._ptr + torch.arange(m, device=self.device)) % self.capacity
        for store, values in zip(self._data, batch, strict=True):
            if values is None:  # (no terminal flags: no step ended an episode)
                store[idx] = False
            else:
                store[idx] = values.to(device=self.device, dtype=store.dtype)
        self._ptr = (self._ptr + m) % self.capacity
        self._size = min(self._size + m, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Transitions:
        """Uniformly sample ``batch_size`` stored transitions with replacement."""
        if self._size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        idx = torch.randint(self._size, (batch_size,), generator=generator, device=self.device)
        return self._data.index(idx)
