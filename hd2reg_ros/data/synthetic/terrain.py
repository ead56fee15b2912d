"""Rough terrain with a graded road through it: metres of relief, ramps, cuttings and embankments, banked bends.

World frame: x, y horizontal, z up, metres. A :class:`RoadTerrain` is a drop-in for :class:`.scene.GroundModel`
(``height``, ``gradient``, ``flat``), so every placement, the ground mesh, the drive and the actors follow it.

How it is built, and why (a road is designed, not a sample of the hills it crosses):

- *Grade line* (the road's vertical alignment): ramps of constant grade, each 80-200 m long, up or down by
  2-9 % (a quarter of them level), joined by smooth vertical curves (the grade is a monotone spline through the
  ramps' grades, so it never exceeds them). The road's height at arc length s is its integral: over a 200 m
  drive typically several metres of climb or descent, at most 9 % grade anywhere.
- *Cross section*: across the road, up to ``inner`` metres (road, sidewalk and a metre of verge), the surface is
  the grade line tilted by the bend's superelevation (up to 6 % in the tightest bends, the outside of the bend
  higher, so a vehicle rolls into the curve as on a real road).
- *Natural ground*: the grade line spread smoothly over the plane (a Gaussian-weighted mean of its heights,
  sigma 30 m, so the land rises and falls with the road and has no seams) plus hills (:class:`.scene.GroundModel`,
  wavelengths 800-60 m, +-3 m, slopes <= 5 %). Beyond the cross section the ground blends into it over ``bank``
  metres (a smoothstep): where the hills rise above the road it runs through a cutting, where they fall away on an
  embankment, and the vertical curves of the grade line are smoothed out of the land around them.

The ground mesh (2 m cells) follows :meth:`RoadTerrain.height` to a few mm on the road and within ~10 cm on the
banks' curved edges.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.spatial import cKDTree

from .scene import GroundModel
from .trajectory import Polyline

_HILL_WAVELENGTHS = np.array([800.0, 400.0, 200.0, 100.0, 60.0])
_HILL_SLOPES = np.array([0.015, 0.013, 0.01, 0.007, 0.004])  # per component, before a U(0.7, 1) draw: <= 5 %
_MAX_GRADE = 0.09
_RAMP_LENGTH = (80.0, 200.0)
_LEVEL_PROB = 0.25
_MAX_SUPERELEVATION = 0.06
_FULL_BANK_CURVATURE = 1.0 / 60.0  # bends of 60 m radius and tighter get the full superelevation
_SPREAD_SIGMA = 30.0  # metres: how far the grade line's heights spread into the land around it
_SPREAD_STEP = 5.0  # road samples of the spread, metres apart
_SPREAD_NEIGHBOURS = 64  # nearest samples weighted (+-160 m of road: the next weight is < 1e-6)


@dataclass(frozen=True, eq=False)
class RoadTerrain:
    """The road graded through rough land (module docstring).

    hills: the land's own relief; road: the centreline; grade_s, grade: (G,) knots of the grade line's grade
    (dz/ds) over arc length; superelevation: (M,) cross slope at the centreline's vertices (dz per metre
    leftwards); inner: half width of the graded cross section; bank: width of the blend into the land.
    """

    hills: GroundModel
    road: Polyline
    grade_s: np.ndarray
    grade: np.ndarray
    superelevation: np.ndarray
    inner: float
    bank: float = 10.0

    @classmethod
    def random(cls, rng: np.random.Generator, path_xy: np.ndarray, inner: float) -> "RoadTerrain":
        """Hills and grade line drawn from ``rng`` for the (M, 2) centreline ``path_xy``."""
        k = 2.0 * np.pi / _HILL_WAVELENGTHS
        slopes = _HILL_SLOPES * rng.uniform(0.7, 1.0, size=len(k))
        angle = rng.uniform(0.0, 2.0 * np.pi, size=len(k))
        hills = GroundModel(slopes / k, k[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1),
                            rng.uniform(0.0, 2.0 * np.pi, size=len(k)))
        road = Polyline(path_xy)
        knots = [0.0]
        while knots[-1] < road.length:
            knots.append(knots[-1] + rng.uniform(*_RAMP_LENGTH))
        grade = rng.choice([-1.0, 1.0], size=len(knots)) * rng.uniform(0.02, _MAX_GRADE, size=len(knots))
        grade[rng.random(len(knots)) < _LEVEL_PROB] = 0.0
        return cls(hills, road, np.array(knots), grade, _superelevation(road), float(inner))

    @property
    def flat(self) -> bool:
        """Never the plane z = 0."""
        return False

    @cached_property
    def _grade_line(self) -> PchipInterpolator:
        """z(s) of the grade line, 0 at s = 0: the antiderivative of the grade's pchip (C2: smooth pitch)."""
        return PchipInterpolator(self.grade_s, self.grade).antiderivative()

    @cached_property
    def _spread(self) -> tuple[cKDTree, np.ndarray]:
        s = np.arange(0.0, self.road.length + 0.5 * _SPREAD_STEP, _SPREAD_STEP)
        return cKDTree(self.road.position(s)), self.road_height(s)

    def road_height(self, s: np.ndarray) -> np.ndarray:
        """(N,) arc lengths -> (N,) height of the grade line (the road surface on the centreline)."""
        return self._grade_line(np.clip(np.asarray(s, dtype=np.float64), 0.0, self.road.length))

    def land_height(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world xy -> (N,) height of the natural ground (before the road is cut or filled into it)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        tree, heights = self._spread
        d, j = tree.query(xy, k=min(_SPREAD_NEIGHBOURS, tree.n))
        d, j = d.reshape(len(xy), -1), j.reshape(len(xy), -1)
        w = np.exp(-0.5 * ((d - d[:, :1]) / _SPREAD_SIGMA) ** 2)  # relative to the nearest: no underflow far out
        return (w * heights[j]).sum(axis=1) / w.sum(axis=1) + self.hills.height(xy)

    def height(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world xy -> (N,) float64 ground z."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        s, lateral = self.road.project(xy)
        z = self.road_height(s) + np.interp(s, self.road.s, self.superelevation) * lateral
        u = np.clip((np.abs(lateral) - self.inner) / self.bank, 0.0, 1.0)
        off = u > 0.0  # the land is only needed beyond the graded cross section
        if off.any():
            blend = u[off] * u[off] * (3.0 - 2.0 * u[off])  # 0 on the graded section, 1 on the land
            z[off] += blend * (self.land_height(xy[off]) - z[off])
        return z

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
