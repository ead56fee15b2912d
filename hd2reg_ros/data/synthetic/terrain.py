"""Rough terrain with a graded road through it: metres of relief, cuttings and embankments, banked bends.

World frame: x, y horizontal, z up, metres. A :class:`RoadTerrain` is a drop-in for :class:`.scene.GroundModel`
(``height``, ``gradient``, ``flat``), so every placement, the ground mesh, the drive and the actors follow it.

How it is built, and why (a road is not a heightfield sample of the hills it crosses):

- *Hills*: the natural ground is a :class:`.scene.GroundModel` of five components, wavelengths 1000 m down to
  60 m, with metres of relief and slopes up to ~6.5 %.
- *Grade line*: along the road the surface is the hills' height under the centreline plus a slow cut / fill
  profile (+-1 m, periods 200-400 m): where the profile is positive the road runs on an embankment, where it is
  negative through a cutting. Grade = hills + profile, at most ~8.5 %.
- *Cross section*: across the road, up to ``inner`` metres (road, sidewalk and a metre of verge), the surface is
  the grade line tilted by the bend's superelevation (up to 6 % in the tightest bends, the outside of the bend
  higher, so a vehicle rolls into the curve as on a real road), not by the hills' cross slope. Beyond it the
  ground blends into the hills over ``bank`` metres (a smoothstep): the embankment's or cutting's side slope,
  steep where a hillside is crossed.

The ground mesh (2 m cells) follows :meth:`RoadTerrain.height` to a few mm on the road and within ~10 cm on the
banks' curved edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import GroundModel
from .trajectory import Polyline

_WAVELENGTHS = np.array([1000.0, 500.0, 250.0, 120.0, 60.0])
_SLOPES = np.array([0.022, 0.02, 0.012, 0.007, 0.004])  # per component, before a U(0.7, 1) draw: sum <= 6.5 %
_MAX_SUPERELEVATION = 0.06
_FULL_BANK_CURVATURE = 1.0 / 60.0  # bends of 60 m radius and tighter get the full superelevation


@dataclass(frozen=True, eq=False)
class RoadTerrain:
    """Natural ground ``hills`` with the road graded through it (module docstring).

    hills: the natural ground; road: the centreline; profile_*: the cut / fill profile c(s) =
    sum_k a_k sin(w_k s + phi_k) along the road (metres, rad/m, rad); superelevation: (M,) cross slope at the
    centreline's vertices (dz per metre leftwards); inner: half width of the graded cross section; bank: width
    of the blend into the hills.
    """

    hills: GroundModel
    road: Polyline
    profile_amplitudes: np.ndarray
    profile_wavenumbers: np.ndarray
    profile_phases: np.ndarray
    superelevation: np.ndarray
    inner: float
    bank: float = 10.0

    @classmethod
    def random(cls, rng: np.random.Generator, path_xy: np.ndarray, inner: float) -> "RoadTerrain":
        """Hills, profile and superelevation drawn from ``rng`` for the (M, 2) centreline ``path_xy``."""
        k = 2.0 * np.pi / _WAVELENGTHS
        slopes = _SLOPES * rng.uniform(0.7, 1.0, size=len(k))
        angle = rng.uniform(0.0, 2.0 * np.pi, size=len(k))
        hills = GroundModel(slopes / k, k[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1),
                            rng.uniform(0.0, 2.0 * np.pi, size=len(k)))
        # Cut / fill: two slow terms, slope <= 2 % together.
        periods = rng.uniform(200.0, 400.0, size=2)
        w = 2.0 * np.pi / periods
        amplitudes = np.minimum(rng.uniform(0.5, 1.0, size=2), 0.01 / w)
        road = Polyline(path_xy)
        return cls(hills, road, amplitudes, w, rng.uniform(0.0, 2.0 * np.pi, size=2),
                   _superelevation(road), float(inner))

    @property
    def flat(self) -> bool:
        """Never the plane z = 0."""
        return False

    def road_height(self, s: np.ndarray) -> np.ndarray:
        """(N,) arc lengths -> (N,) height of the grade line (the road surface on the centreline)."""
        s = np.asarray(s, dtype=np.float64)
        profile = np.sin(s[:, None] * self.profile_wavenumbers + self.profile_phases) @ self.profile_amplitudes
        return self.hills.height(self.road.position(s)) + profile

    def height(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world xy -> (N,) float64 ground z."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        s, lateral = self.road.project(xy)
        graded = self.road_height(s) + np.interp(s, self.road.s, self.superelevation) * lateral
        u = np.clip((np.abs(lateral) - self.inner) / self.bank, 0.0, 1.0)
        blend = u * u * (3.0 - 2.0 * u)  # 0 on the graded section, 1 on the natural ground
        return graded + blend * (self.hills.height(xy) - graded)

    def gradient(self, xy: np.ndarray, h: float = 0.05) -> np.ndarray:
        """(N, 2) world xy -> (N, 2) float64 (dz/dx, dz/dy), central differences over ``h`` metres."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        dx, dy = np.array([h, 0.0]), np.array([0.0, h])
        return np.stack([self.height(xy + dx) - self.height(xy - dx),
                         self.height(xy + dy) - self.height(xy - dy)], axis=1) / (2.0 * h)


def _superelevation(road: Polyline) -> np.ndarray:
    """(M,) cross slope per centreline vertex: proportional to the curvature (smoothed over ~30 m), capped at 6 %,
    positive (left side higher) in right-hand bends, so the outside of every bend is raised."""
    curvature = np.gradient(road.heading(road.s), road.s)
    step = max(float(np.median(np.diff(road.s))), 1e-6)
    width = max(1, int(round(30.0 / step)))
    smooth = np.convolve(np.pad(curvature, width // 2, mode="edge"), np.ones(width) / width, mode="same")
    smooth = smooth[width // 2: width // 2 + len(curvature)]
    return -np.clip(smooth / _FULL_BANK_CURVATURE, -1.0, 1.0) * _MAX_SUPERELEVATION
