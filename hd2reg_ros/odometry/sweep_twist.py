"""A sweep's own twist, measured on the local map from the sweep's earlier and later halves (``odometry.
deskew_refine: split``).

The constant-velocity deskew (:mod:`.deskew`) moves a sweep with the motion model's twist: the motion between
earlier frames, smoothed. A driver stamps a sweep at its start, so the sweep spans the *next* interval, which no
earlier motion measures; a hand turning the sensor changes its rate by tens of deg/s from one sweep to the next,
and the sweep is then deskewed degrees wrong at its end (six held-out hand-held walks with distortion: drift
12.8 % mean with that deskew alone, 1.25 % with this one, docs/HANDHELD_DISTORTED.md; without distortion 0.22 %,
docs/HANDHELD.md).

The sweep itself measures it. Deskewed with a twist xi' where the sensor moved with xi, the points fired around
time tau register onto the map at ``T exp(tau (xi - xi'))`` (first order), T the pose at the stamp. So the
earlier half (mean time tau_a) and the later half (tau_b), each registered onto the map from T, give poses T_a
and T_b with ``T_a^-1 T_b = exp((tau_b - tau_a)(xi - xi'))``: ``xi = xi' + log(T_a^-1 T_b) / (tau_b - tau_a)``.
The sweep is deskewed again with it and registered whole; twice, as the relation is first order. KISS-ICP
deskews with the previous motion only; CT-ICP optimises a begin and an end pose per sweep. This is CT-ICP's
two-pose idea on KISS-ICP's map with the registrations this package already has, so nothing is written by hand
beyond the relation above.

Where the halves look opposite ways (a 360-deg sweep: each half is one side of the scene) their unequal
constraints shift their positions apart by more than a velocity error does, so there only the rate is measured
and the velocity stays the motion model's; where they look the same way (a forward-looking rosette that fills its
field of view in every part of the sweep) the whole twist. A correction is kept only when both halves register
without degeneracy and the new twist stays within the motion bounds (``odometry.max_angular_rate_dps``,
``max_speed_mps``); otherwise the first deskew stands (the tracker counts both outcomes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..registration.preprocess import clean_cloud
from .deskew import deskew
from .local_map import LocalMap
from .motion_model import se3_log

ITERATIONS = 2
"""Measure-and-deskew rounds per sweep (the relation is first order in the twist's error)."""
SAME_VIEW_COS = 0.5
"""Halves whose mean viewing directions are closer than this cosine see the same view."""
MIN_HALF_POINTS = 100
"""Fewer ICP points in a half: the halves cannot measure the twist."""


@dataclass
class Sweep:
    """A motion-distorted sweep as admitted: its points as measured, their times and the twist it was deskewed
    with."""

    xyz: np.ndarray  # (N, 3) sensor frame at each point's own time
    times_ns: np.ndarray  # (N,) ns after the stamp
    twist: np.ndarray  # (6,) body-frame (v, omega) per second


@dataclass
class SweepRefinement:
    """What :func:`refine_sweep` found: the pose, the cloud deskewed with the sweep's own twist (cleaned), its map
    subsampling (``LocalMap.downsample``'s first cloud) and the twist."""

    T: np.ndarray
    xyz: np.ndarray
    frame: np.ndarray
    twist: np.ndarray
    sweep_s: float  # the span of the sweep's times, over which the twist was measured


def refine_sweep(local_map: LocalMap, sweep: Sweep, T: np.ndarray, config: Config,
                 rng: np.random.Generator) -> SweepRefinement | None:
    """The sweep deskewed with its own twist and registered onto ``local_map`` from ``T`` (T_map_stamp of the first
    deskew), or None when the halves cannot measure it (the caller keeps the first deskew)."""
    tau = np.asarray(sweep.times_ns, dtype=np.float64) * 1e-9
    split = np.median(tau)
    early, late = tau <= split, tau > split
    if not early.any() or not late.any():
        return None
    tau_gap = float(tau[late].mean() - tau[early].mean())
    if tau_gap <= 0.0:
        return None
    c = config.odometry
    same_view = _same_view(sweep.xyz, early, late)
    twist, pose = np.asarray(sweep.twist, dtype=np.float64), T
    moved = deskew(sweep.xyz, sweep.times_ns, twist)
    for _ in range(ITERATIONS):
        poses = []
        for half in (early, late):
            xyz = clean_cloud(moved[half], config.preprocess, rng).xyz
            frame, source = local_map.downsample(xyz)
            if len(source) < MIN_HALF_POINTS:
                return None
            T_half, degenerate = local_map.register(source, pose, frame=frame)
            if degenerate:
                return None
            poses.append(T_half)
        correction = se3_log(np.linalg.inv(poses[0]) @ poses[1]) / tau_gap
        # Halves looking opposite ways: the rate only (module docstring).
        candidate = twist + correction if same_view else np.concatenate([twist[:3], twist[3:] + correction[3:]])
        if np.degrees(np.linalg.norm(candidate[3:])) > c.max_angular_rate_dps \
                or np.linalg.norm(candidate[:3]) > c.max_speed_mps:
            return None
        twist = candidate
        moved = deskew(sweep.xyz, sweep.times_ns, twist)  # the next round's halves come from it too
        cloud = clean_cloud(moved, config.preprocess, rng).xyz
        frame, source = local_map.downsample(cloud)
        pose, degenerate = local_map.register(source, pose, frame=frame)
        if degenerate:
            return None
    return SweepRefinement(pose, cloud, frame, twist, float(tau.max() - tau.min()))


def _same_view(xyz: np.ndarray, early: np.ndarray, late: np.ndarray) -> bool:
    """Whether both halves look the same way (a forward-looking pattern that fills its field of view in every
    part of the sweep, like a rosette) rather than opposite ways (a spinning sensor's half turns): the cosine of
    their mean viewing directions."""
    unit = xyz / np.maximum(np.linalg.norm(xyz, axis=1, keepdims=True), 1e-9)
    a, b = unit[early].mean(axis=0), unit[late].mean(axis=0)
    return float(a @ b) > SAME_VIEW_COS * float(np.linalg.norm(a) * np.linalg.norm(b))
