"""The record every registration backend returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class RegistrationResult:
    """Outcome of registering a source cloud onto a target cloud.

    ``T_target_source`` (4, 4) maps source points into the target frame. When ``success`` is False the transform
    must not be used as a pose: ``reason`` says why, and the transform is the identity.

    ``evidence`` is what the result says about itself (:class:`~hd2reg_ros.registration.acceptance.Evidence` as a
    dict: overlap, structure overlap, RMSE, stage inliers and ratios, coarse-to-final change, scores); ``success``
    is decided from it by the calibrated acceptance tests (docs/ACCEPTANCE.md), whose failure reasons start with
    ``"acceptance: "``. Empty when registration stopped before there was a transform to judge.
    """

    T_target_source: np.ndarray
    success: bool
    reason: str = ""
    fitness: float = 0.0
    inlier_rmse: float = float("nan")
    information: np.ndarray | None = None  # (6, 6) point-to-plane information, order (rx, ry, rz, tx, ty, tz)
    counts: dict[str, int] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)
    evidence: dict = field(default_factory=dict)

    @classmethod
    def failure(cls, reason: str, **kwargs) -> "RegistrationResult":
        return cls(T_target_source=np.eye(4), success=False, reason=reason, **kwargs)

    def summary(self) -> dict:
        """JSON-friendly view (the transform as nested lists)."""
        return {
            "success": self.success,
            "reason": self.reason,
            "fitness": self.fitness,
            "inlier_rmse": self.inlier_rmse,
            "T_target_source": self.T_target_source.tolist(),
            "counts": dict(self.counts),
            "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()},
            "evidence": dict(self.evidence),
        }
