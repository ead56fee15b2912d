"""Whether a keyframe check's result may correct the tracking: decided by evidence, never by trusting one side.

At a keyframe the registrar measures the motion R = T_old_new between the previous keyframe and the new one; the
tracking has its own, M = inv(T_world_old) @ T_world_new. They rarely agree to the millimetre, and neither is
right by rank: the registrar's GICP on a ~20 m pair is usually the more accurate, but on relief and sparse rings it
can settle 1.3 m off in z and 2.4 deg in pitch with every acceptance test passed (the issue's VLP-32 drive over
undulating terrain: four such corrections, each published as a jump). So the two estimates are weighed:

- both poses are scored on the same points: the new keyframe's points within a gate of the old keyframe's, and
  their RMSE;
- within a plausible tracking drift (``|R - M|`` within three results' noise, 3x ``base_translation_m`` /
  ``base_rotation_deg``, plus ``keyframe_correction_max_pct`` % of the keyframes' distance in translation and
  ``keyframe_correction_max_deg_per_m`` per metre in rotation: local-map tracking drifts about 1 % on the
  benchmark's drives) they may be fused, ``keyframe_correction_gain`` of the way from M to R, unless the tracked
  pose fits the pair clearly better (``Fit.clearly_better_than``). The default gain is 0: M stays. Neither is
  right by rank: on a static town the registrar's keyframe motion removes the tracking's drift, on relief with a
  sparse sensor its pitch can be the worse of the two, and a fused track moves the keyframes the global path
  registers onto (docs/BENCHMARKS.md holds the default's figures);
- beyond it, R is applied in full only when it fits clearly better: a tracking that jumped (a kidnapped or
  mis-stamped scan that ICP absorbed) is caught, a registrar result off by a metre in z on relief is not applied.
  The nearest-neighbour score cannot rank poses a few tenths of a degree apart (the registrar's GICP is finer),
  which is why it only vetoes or confirms large differences.

A refused correction changes nothing and is counted with its size; an applied one is counted with its size and
told by the next step (``OdometryStep.correction``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..config import OdometryConfig
from ..geometry.subsample import grid_subsample
from .motion_model import deviation

SCORE_VOXEL_M = 0.5  # both keyframes at this voxel before scoring (the tracking map's scale)
SCORE_GATE_M = 1.0  # a new-keyframe point within this of the old keyframe supports the pose
CLEAR_SUPPORT = 0.05  # a pose that fits clearly better lays this much more of the points ...
CLEAR_RMSE_RATIO = 0.7  # ... or as many, this much closer


@dataclass
class Fit:
    """How well a pose lays the new keyframe onto the old one."""

    inliers: float  # fraction of the new keyframe's points within SCORE_GATE_M of the old keyframe's
    rmse_m: float  # RMSE of those distances

    def clearly_better_than(self, other: "Fit") -> bool:
        """``CLEAR_SUPPORT`` more of the points, or as much support at ``CLEAR_RMSE_RATIO`` of the other's RMSE or
        less: what a correction beyond a plausible drift needs, and what vetoes a plausible one."""
        if self.inliers >= other.inliers + CLEAR_SUPPORT:
            return True
        return self.inliers >= other.inliers - 1e-3 and self.rmse_m <= CLEAR_RMSE_RATIO * other.rmse_m


def _vs(registrar: Fit, tracking: Fit) -> str:
    return (f"support {registrar.inliers:.3f} vs {tracking.inliers:.3f}, RMSE {registrar.rmse_m:.3f} vs "
            f"{tracking.rmse_m:.3f} m")


@dataclass(frozen=True)
class CorrectionLimits:
    """The plausible tracking drift between two keyframes: ``base_m`` / ``base_deg`` (three results' noise)
    plus ``pct`` % of their distance and ``deg_per_m`` per metre."""

    base_m: float
    base_deg: float
    pct: float
    deg_per_m: float
    gain: float = 1.0  # fraction of a plausible correction applied

    @classmethod
    def of(cls, config: OdometryConfig) -> "CorrectionLimits":
        return cls(3.0 * config.base_translation_m, 3.0 * config.base_rotation_deg,
                   config.keyframe_correction_max_pct, config.keyframe_correction_max_deg_per_m,
                   config.keyframe_correction_gain)


@dataclass
class Decision:
    apply: bool
    why: str  # what the step's reason tells
    dev_m: float
    dev_deg: float
    gain: float = 1.0  # the fraction of the correction to apply (``scale_motion``)


def fit(tree: cKDTree, new_points: np.ndarray, T_old_new: np.ndarray) -> Fit:
    """Score ``T_old_new`` (4, 4): new_points (N, 3) in the new keyframe's frame, tree over the old one's."""
    warped = new_points @ T_old_new[:3, :3].T + T_old_new[:3, 3]
    dist, _ = tree.query(warped, distance_upper_bound=SCORE_GATE_M)
    inside = np.isfinite(dist)
    if not inside.any():
        return Fit(0.0, float("inf"))
    return Fit(float(inside.mean()), float(np.sqrt(np.mean(dist[inside] ** 2))))


def judge_correction(old_xyz: np.ndarray, new_xyz: np.ndarray, registrar: np.ndarray, tracked: np.ndarray,
                     limits: CorrectionLimits) -> Decision:
    """Apply the registrar's keyframe motion or keep the tracked one (module docstring).

    old_xyz, new_xyz: (N, 3) cleaned keyframe points, each in its own sensor frame; registrar, tracked: (4, 4)
    T_old_new.
    """
    dev_m, dev_deg = deviation(registrar, tracked)
    distance = float(np.linalg.norm(tracked[:3, 3]))
    max_m = limits.base_m + 0.01 * limits.pct * distance
    max_deg = limits.base_deg + limits.deg_per_m * distance
    size = f"{dev_m:.2f} m / {dev_deg:.2f} deg"
    old = grid_subsample(np.asarray(old_xyz, dtype=np.float64), SCORE_VOXEL_M)
    new = grid_subsample(np.asarray(new_xyz, dtype=np.float64), SCORE_VOXEL_M)
    tree = cKDTree(old)
    by_registrar, by_tracking = fit(tree, new, registrar), fit(tree, new, tracked)
    if dev_m > max_m or dev_deg > max_deg:
        if by_registrar.clearly_better_than(by_tracking):  # the tracking jumped (a kidnapped or mis-stamped scan)
            return Decision(True, f"re-anchored on the registrar by {size}, beyond a plausible drift but fitting "
                                  f"the keyframes clearly better ({_vs(by_registrar, by_tracking)})", dev_m, dev_deg)
        return Decision(False, f"registrar off the tracking by {size}, beyond a plausible drift over {distance:.1f} "
                               f"m ({max_m:.2f} m / {max_deg:.2f} deg) without a clearly better fit "
                               f"({_vs(by_registrar, by_tracking)}): tracking kept", dev_m, dev_deg)
    if by_tracking.clearly_better_than(by_registrar):
        return Decision(False, f"registrar off the tracking by {size} and the tracking fits the keyframes clearly "
                               f"better ({_vs(by_registrar, by_tracking)}): tracking kept", dev_m, dev_deg)
    gain = limits.gain
    if gain <= 0.0:
        return Decision(False, f"registrar off the tracking by {size}, within a plausible drift: tracking kept "
                               f"(keyframe_correction_gain 0)", dev_m, dev_deg, 0.0)
    return Decision(True, f"re-anchored {gain:.0%} of the way to the registrar's {size}", dev_m, dev_deg, gain)
