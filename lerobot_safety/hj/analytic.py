r"""A small analytic system with a known discrete-time viability kernel, for testing the HJ filter.

Double integrator driving toward a wall, with the true state used as the "latent" ``z = [x, v]``:

.. math::

    x_{t+1} = x_t + dt\, v_t, \qquad v_{t+1} = v_t + dt\, u_t, \qquad u_t \in [-u_{max}, u_{max}],

failure iff ``x > wall`` (margin ``l(z) = wall - x``). Since every future position is non-decreasing in
every past control, full braking ``u = -u_max`` minimises all future positions at once, so a state is
viable iff the full-braking trajectory never crosses the wall. With ``c = dt * u_max`` the velocity
stays positive for the first ``K = ceil(v / c)`` steps (``K = 0`` if ``v <= 0``), and the largest
position reached is

.. math::

    x_{max}(x, v) = x + dt \sum_{k=0}^{K-1} (v - k c) = x + dt\,(K v - c K (K - 1) / 2),

the discrete-time counterpart of the continuous ``x + v^2 / (2 u_max)``. The viability kernel is
``{x_max(x, v) <= wall}`` (which implies ``x <= wall``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from lerobot_safety.hj.dynamics import LatentDynamics

__all__ = ["DoubleIntegratorWall"]


@dataclass(frozen=True)
class DoubleIntegratorWall:
    """Double integrator ``z = [x, v]`` with a wall at ``x = wall`` (see module docstring)."""

    dt: float = 0.1
    u_max: float = 1.0
    wall: float = 1.0

    def step(self, z: Tensor, a: Tensor) -> Tensor:
        """``[x, v], u -> [x + dt v, v + dt u]`` with ``u`` clipped to ``[-u_max, u_max]``."""
        u = a[..., 0].clamp(-self.u_max, self.u_max)
        x, v = z[..., 0], z[..., 1]
        return torch.stack([x + self.dt * v, v + self.dt * u], dim=-1)

    def margin(self, z: Tensor) -> Tensor:
        """Signed distance to the wall ``l = wall - x`` (negative iff failed)."""
        return self.wall - z[..., 0]

    def dynamics(self) -> LatentDynamics:
        """The system as :class:`LatentDynamics` with actions in ``[-u_max, u_max]``."""
        return LatentDynamics(
            self.step,
            self.margin,
            latent_dim=2,
            action_dim=1,
            action_low=torch.tensor([-self.u_max]),
            action_high=torch.tensor([self.u_max]),
        )

    def braking_max_position(self, z: Tensor) -> Tensor:
        """``x_max(x, v)``: the largest position of the full-braking trajectory (closed form, ``[B]``)."""
        x, v = z[..., 0].double(), z[..., 1].double()
        c = self.dt * self.u_max
        k = torch.where(v > 0, torch.ceil(v / c), torch.zeros_like(v))
        return (x + self.dt * (k * v - c * k * (k - 1) / 2)).to(z.dtype)

    def viable(self, z: Tensor) -> Tensor:
        """Membership of the discrete-time viability kernel, ``x_max(x, v) <= wall`` (``[B]`` bool)."""
        return self.braking_max_position(z) <= self.wall

    def uniform_states(
        self,
        n: int,
        x_range: tuple[float, float],
        v_range: tuple[float, float],
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """``n`` states uniform in the box ``x_range x v_range`` (``[n, 2]``)."""
        lo = torch.tensor([x_range[0], v_range[0]])
        hi = torch.tensor([x_range[1], v_range[1]])
        return lo + (hi - lo) * torch.rand(n, 2, generator=generator)
