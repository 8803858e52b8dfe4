"""Analytic rice model of the Rice Pouring task: fill level from tilt, weir outflow, ballistic grains, landing.

Real granular particles are too slow in MuJoCo beyond about 50 grains (``SIM_NOTES.md``), so the rice is a
model, stepped once per control step, and only the grains that left the bottle are drawn (mocap bodies: small boxes with a random yaw).

**Bottle profile.** The bottle is axisymmetric; the model works in its *tilt plane* (the plane of the
bottle axis and gravity), where the interior is the polygon of :meth:`RiceParams.profile`: a body of
inner half-width ``body_radius`` up to ``shoulder_z``, a straight shoulder narrowing to the neck
(``neck_radius``) at ``neck_z``, and the neck up to the mouth at ``mouth_z`` (bottle frame: ``z`` along the
axis from the inner bottom, ``s`` across it, positive toward the downhill side). Rice content is measured as
area of this 2-D section (grains per area constant): a 2-D reduction of the solid of revolution, which
keeps every quantity a polygon clip and a shoelace sum.

**Fill level from tilt.** At tilt ``theta`` (angle between the bottle axis and the vertical) a point's height
is ``z cos(theta) - s sin(theta)``. The rice surface is a level line (rice treated like a liquid: no angle of
repose), at the height ``h_s`` where the area of the profile below it equals the content; the centroid of
that region is the rice's centre of mass. The bottle *retains* at most the area below its lower lip
``(s, z) = (neck_radius, mouth_z)``; the tilt at which the full content first reaches the lip is the
**pour angle** (:attr:`BottleModel.pour_angle`, about 48 degrees with the defaults).

**Weir outflow.** When the content exceeds what the bottle retains, the surface stands ``H = h_s - h_lip``
above the lip and rice leaves at the 2-D weir rate ``q = weir_coefficient * sqrt(2 g) * H^1.5`` (area per
second, converted to grains), capped at ``max_rate`` grains per second (the mouth's discharge limit, as in
Beverloo's law for granular outflow) and never more than the excess over the retained area in one step, so
the bottle never drains below its lip: below the pour angle nothing leaves, past it the rate grows with
tilt and with fill. Whole grains are emitted as the fractional outflow accumulates.

**Falling grains.** Each emitted grain starts at the lower lip (spread across the mouth) with the mouth's
velocity plus the outflow speed ``sqrt(2 g H)`` along the bottle axis, falls ballistically (no drag) and
lands (lying on its side) where its parabola meets the plate top (inside the plate), the stand around it or the table. Landed grains spread
out: a grain settles on the free cell of a hexagonal lattice of spacing ``cell`` nearest to its impact
point (on the plate, or off it), so landed grains never overlap and each stays visible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRAVITY = 9.81


@dataclass(frozen=True)
class RiceParams:
    """Every constant of the rice model (metres, kilograms, seconds; see the module docstring)."""

    n_full: int = 60  # grains in a full bottle (each drawn grain stands for a clump of real rice)
    rice_mass: float = 0.30  # kg of rice in a full bottle
    bottle_mass: float = 0.10  # kg, the empty bottle
    fill_fraction: float = 0.93  # share of the interior section a full bottle's rice occupies (up the neck)
    body_radius: float = 0.018  # inner half-width of the body
    shoulder_z: float = 0.11
    neck_radius: float = 0.012  # a wide-mouthed bottle: a full one pours from about 48 degrees
    neck_z: float = 0.125
    mouth_z: float = 0.145
    wall: float = 0.002
    weir_coefficient: float = 0.6  # discharge coefficient of a sharp-crested weir
    max_rate: float = 45.0  # grains / s through the mouth
    grain_radius: float = 0.0045  # half length of a drawn grain (a box, like a plump rice grain)
    grain_half_width: float = 0.003  # its half width and half height
    cell: float = 0.02  # landing lattice spacing (over 4 grain radii: landed grains stay apart in the image)
    lip_spread: float = 0.8  # emitted grains start uniformly within this fraction of the mouth width

    @property
    def grain_mass(self) -> float:
        return self.rice_mass / self.n_full

    def profile(self) -> np.ndarray:
        """Interior polygon ``[K, 2]`` of ``(s, z)`` points, counter-clockwise."""
        r, n = self.body_radius, self.neck_radius
        return np.array([(-r, 0.0), (r, 0.0), (r, self.shoulder_z), (n, self.neck_z), (n, self.mouth_z),
                         (-n, self.mouth_z), (-n, self.neck_z), (-r, self.shoulder_z)])

    @property
    def full_area(self) -> float:
        return self.fill_fraction * polygon_area(self.profile())


DEFAULT_RICE = RiceParams()


# ---------------------------------------------------------------------------------------------- geometry
def polygon_area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def polygon_centroid(poly: np.ndarray) -> np.ndarray:
    x, y = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = 0.5 * cross.sum()
    return np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6.0 * a)


def heights(poly: np.ndarray, theta: float) -> np.ndarray:
    """Height of each ``(s, z)`` point above the bottle bottom's centre at tilt ``theta``."""
    return poly[:, 1] * np.cos(theta) - poly[:, 0] * np.sin(theta)


def clip_below(poly: np.ndarray, theta: float, level: float) -> np.ndarray:
    """The part of a convex-or-not simple polygon below height ``level`` (one Sutherland-Hodgman pass)."""
    h = heights(poly, theta) - level
    out = []
    n = len(poly)
    for i in range(n):
        j = (i + 1) % n
        if h[i] <= 0:
            out.append(poly[i])
        if (h[i] <= 0) != (h[j] <= 0):
            t = h[i] / (h[i] - h[j])
            out.append(poly[i] + t * (poly[j] - poly[i]))
    return np.asarray(out).reshape(-1, 2)


def lip_height(theta: float, p: RiceParams) -> float:
    """Height of the lower lip ``(neck_radius, mouth_z)`` at tilt ``theta``."""
    return float(p.mouth_z * np.cos(theta) - p.neck_radius * np.sin(theta))


def level_table(poly: np.ndarray, theta: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface heights ``[n]`` and the area ``[n]`` and centroid ``[n, 2]`` (``(s, z)``) of the profile below each.

    In coordinates ``u`` (along a level line) and ``h`` (height), rotated from ``(s, z)`` by the tilt, a level
    line crosses the counter-clockwise profile's rising edges on its right and falling edges on its left, so
    its length inside is ``sum(u_rising) - sum(u_falling)``, piecewise linear in ``h``; area and first moments
    are its integrals (trapezoid rule on ``n`` levels).
    """
    c, s_ = np.cos(theta), np.sin(theta)
    u = poly[:, 0] * c + poly[:, 1] * s_
    h = poly[:, 1] * c - poly[:, 0] * s_
    ui, uj, hi, hj = u, np.roll(u, -1), h, np.roll(h, -1)
    levels = np.linspace(h.min(), h.max(), n)
    lv = levels[:, None]
    dh = hj - hi
    crossing = (lv >= np.minimum(hi, hj)) & (lv < np.maximum(hi, hj)) & (dh != 0)
    t = np.where(dh != 0, (lv - hi) / np.where(dh != 0, dh, 1.0), 0.0)
    uc = ui + t * (uj - ui)
    sign = np.sign(dh) * crossing
    width = (sign * uc).sum(axis=1)
    moment_u = (sign * uc**2 / 2).sum(axis=1)
    step = np.diff(levels)
    area = np.concatenate([[0.0], np.cumsum(0.5 * (width[1:] + width[:-1]) * step)])
    mh = np.concatenate([[0.0], np.cumsum(0.5 * (width[1:] * levels[1:] + width[:-1] * levels[:-1]) * step)])
    mu = np.concatenate([[0.0], np.cumsum(0.5 * (moment_u[1:] + moment_u[:-1]) * step)])
    safe = np.maximum(area, 1e-15)
    cu, ch = mu / safe, mh / safe
    cu[0], ch[0] = cu[1], ch[1]
    return levels, area, np.column_stack([cu * c - ch * s_, cu * s_ + ch * c])


@dataclass
class FillState:
    """The rice inside the bottle at one tilt: surface, centre of mass (bottle frame ``(s, z)``), head."""

    area: float
    level: float
    centroid: np.ndarray
    head: float  # surface height above the lower lip (0 while below it)


class BottleModel:
    """Fill level, centre of mass and outflow of the rice (module docstring), fast enough for every step.

    For each tilt (quantised to ``tilt_step`` radians) it tabulates, once, the area and centroid of the profile
    below ``levels`` equally spaced surface heights (:func:`level_table`); a fill state is then interpolation.
    """

    def __init__(self, p: RiceParams = DEFAULT_RICE, levels: int = 256, tilt_step: float = np.radians(0.25)):
        self.p = p
        self.poly = p.profile()
        self.n_levels = levels
        self.tilt_step = tilt_step
        self._tables: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.area_per_grain = p.full_area / p.n_full
        k = 0
        while self.retained(k * tilt_step) >= p.full_area and k * tilt_step < np.pi / 2:
            k += 1
        self.pour_angle = k * tilt_step  # first tilt at which a full bottle spills (its own tables)

    def _table(self, theta: float) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        k = int(np.rint(abs(float(theta)) / self.tilt_step))
        if k not in self._tables:
            self._tables[k] = level_table(self.poly, k * self.tilt_step, self.n_levels)
        return (k * self.tilt_step, *self._tables[k])

    def retained(self, theta: float) -> float:
        """Most rice area the bottle holds at tilt ``theta``: the profile below its lower lip."""
        th, levels, areas, _ = self._table(theta)
        return float(np.interp(lip_height(th, self.p), levels, areas))

    def state(self, theta: float, area: float) -> FillState:
        th, levels, areas, cents = self._table(theta)
        if area <= 1e-12:
            return FillState(0.0, float(levels[0]), np.zeros(2), 0.0)
        level = float(np.interp(area, areas, levels))
        centroid = np.array([np.interp(level, levels, cents[:, 0]), np.interp(level, levels, cents[:, 1])])
        return FillState(float(area), level, centroid, max(0.0, level - lip_height(th, self.p)))

    def outflow(self, theta: float, area: float, dt: float) -> float:
        """Rice area leaving the bottle during ``dt`` at tilt ``theta`` with content ``area``."""
        excess = area - self.retained(theta)
        if excess <= 0.0:
            return 0.0
        head = self.state(theta, area).head
        weir = self.p.weir_coefficient * np.sqrt(2 * GRAVITY) * head**1.5
        cap = self.p.max_rate * self.area_per_grain
        return float(min(excess, min(weir, cap) * dt))


# ---------------------------------------------------------------------------------------------- landing
@dataclass(frozen=True)
class Landing:
    """The surfaces grains land on: a plate (disk, top ``plate_top``) on a stand (a box, top ``stand_top``) on
    the table (top ``z = 0``); beyond the table, the floor."""

    plate_center: tuple[float, float]
    plate_radius: float
    plate_top: float
    stand_half: tuple[float, float]  # half extents of the stand around the plate centre
    stand_top: float
    table_low: tuple[float, float]
    table_high: tuple[float, float]
    floor_z: float = -0.75

    def surface(self, xy: np.ndarray) -> float:
        rel = np.asarray(xy, dtype=np.float64) - self.plate_center
        if np.hypot(*rel) <= self.plate_radius:
            return self.plate_top
        if np.all(np.abs(rel) <= self.stand_half):
            return self.stand_top
        lo, hi = np.asarray(self.table_low), np.asarray(self.table_high)
        return 0.0 if np.all(xy >= lo) and np.all(xy <= hi) else self.floor_z


def landing_time(p0: np.ndarray, v0: np.ndarray, z: float) -> float:
    """First ``t >= 0`` with ``p0_z + v0_z t - g t^2 / 2 = z`` (the grain starts above ``z``)."""
    dz = p0[2] - z
    return float((v0[2] + np.sqrt(max(v0[2] ** 2 + 2 * GRAVITY * dz, 0.0))) / GRAVITY)


def ballistic(p0: np.ndarray, v0: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Positions ``[N, 3]`` at times ``t`` ``[N]`` after launch from ``p0`` ``[N, 3]`` with velocities ``v0``."""
    t = np.asarray(t)[:, None]
    return p0 + v0 * t + 0.5 * np.array([0.0, 0.0, -GRAVITY]) * t**2


class GrainField:
    """Grains outside the bottle: launches, flights, landings on a hexagonal lattice (module docstring)."""

    def __init__(self, landing: Landing, p: RiceParams = DEFAULT_RICE):
        self.landing, self.p = landing, p
        self.reset()

    def reset(self) -> None:
        self.p0 = np.zeros((0, 3))
        self.v0 = np.zeros((0, 3))
        self.t0 = np.zeros(0)
        self.t_land = np.zeros(0)
        self.rest = np.zeros((0, 3))
        self._occupied: set[tuple[int, int]] = set()

    @property
    def count(self) -> int:
        return len(self.t0)

    def _lattice(self, i: int, j: int) -> np.ndarray:
        c = self.p.cell
        return np.array([c * (i + 0.5 * j), c * np.sqrt(3) / 2 * j])

    def _settle(self, xy: np.ndarray) -> tuple[np.ndarray, float]:
        """Nearest free lattice cell to the impact point on the same surface (plate or table); its height."""
        c, land = self.p.cell, self.landing
        centre = np.asarray(land.plate_center)
        on_plate = np.hypot(*(xy - centre)) <= land.plate_radius
        rel = xy - centre
        j0 = int(np.rint(rel[1] / (c * np.sqrt(3) / 2)))
        i0 = int(np.rint(rel[0] / c - 0.5 * j0))
        best, best_d = None, np.inf
        for ring in range(1, 40):
            for i in range(i0 - ring, i0 + ring + 1):
                for j in range(j0 - ring, j0 + ring + 1):
                    if (i, j) in self._occupied:
                        continue
                    cell_xy = centre + self._lattice(i, j)
                    r = np.hypot(*(cell_xy - centre))
                    inside = r <= land.plate_radius - self.p.grain_radius
                    outside = r >= land.plate_radius + self.p.grain_radius
                    if (on_plate and not inside) or (not on_plate and not outside):
                        continue
                    d = np.hypot(*(cell_xy - xy))
                    if d < best_d:
                        best, best_d = (i, j), d
            if best is not None and best_d <= ring * c * np.sqrt(3) / 2:
                break
        if best is None:  # a full plate: stack on the impact point
            return xy, land.surface(xy)
        self._occupied.add(best)
        cell_xy = centre + self._lattice(*best)
        return cell_xy, land.surface(cell_xy)

    def launch(self, p0: np.ndarray, v0: np.ndarray, t: float) -> None:
        """A grain leaves the mouth at ``p0`` with velocity ``v0`` at time ``t``."""
        r = self.p.grain_half_width  # a grain rests on its side
        land_z = self.landing.surface(p0[:2])
        t_hit = landing_time(p0, v0, land_z + r)
        impact = ballistic(p0[None], v0[None], np.array([t_hit]))[0]
        z = self.landing.surface(impact[:2])
        if z < land_z:  # it flew past the edge of what lay below its start: land on what lies below the impact
            t_hit = landing_time(p0, v0, z + r)
            impact = ballistic(p0[None], v0[None], np.array([t_hit]))[0]
        xy, z = self._settle(impact[:2]) if z > self.landing.floor_z else (impact[:2], z)
        self.p0 = np.vstack([self.p0, p0])
        self.v0 = np.vstack([self.v0, v0])
        self.t0 = np.append(self.t0, t)
        self.t_land = np.append(self.t_land, t + t_hit)
        self.rest = np.vstack([self.rest, [xy[0], xy[1], z + r]])

    def positions(self, t: float) -> np.ndarray:
        """``[N, 3]`` grain centres at time ``t``: on their parabola while falling, at rest after landing."""
        if not self.count:
            return np.zeros((0, 3))
        flying = t < self.t_land
        pos = self.rest.copy()
        if flying.any():
            pos[flying] = ballistic(self.p0[flying], self.v0[flying], t - self.t0[flying])
        return pos

    def landed(self, t: float) -> np.ndarray:
        return t >= self.t_land
