"""The one plausibility gate: every pose the tracker publishes as measured (``ok``) passed it.

``judge`` sorts a registration result against the motion model's prediction into

- ``accept``: successful, inside the absolute limits (max speed / angular rate x dt) and within the deviation
  tolerance of the prediction, translation and rotation both;
- ``large``: successful and inside the absolute limits, but farther from the prediction than the tolerance (a
  *large correction*): published only after the tracker's cross-check (``closure``);
- ``reject``: failed, or beyond the absolute limits.

``closure`` is that cross-check: the next frame registered onto the anchor (D) and onto the candidate frame (M)
must close the triangle with the candidate C: D = C M, within three registrations' noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import OdometryConfig
from ..geometry.se3 import rotation_angle_deg
from ..registration.result import RegistrationResult
from .motion_model import Tolerance, deviation

ACCEPT, LARGE, REJECT = "accept", "large", "reject"


@dataclass
class Verdict:
    kind: str  # accept | large | reject
    reason: str = ""
    dev_m: float = 0.0
    dev_deg: float = 0.0


def limits(T: np.ndarray, tol: Tolerance) -> str:
    """Reason when the motion T over ``tol.dt`` s breaks the absolute limits, else ''."""
    dist = float(np.linalg.norm(T[:3, 3]))
    if dist > tol.max_m:
        return f"implausible translation {dist:.2f} m over {tol.dt:.2f} s (limit {tol.max_m:.2f} m)"
    angle = rotation_angle_deg(T[:3, :3])
    if angle > tol.max_deg:
        return f"implausible rotation {angle:.1f} deg over {tol.dt:.2f} s (limit {tol.max_deg:.1f} deg)"
    return ""


def judge(result: RegistrationResult, predicted: np.ndarray, tol: Tolerance) -> Verdict:
    if not result.success:
        return Verdict(REJECT, result.reason or "registration failed")
    T = result.T_target_source
    why = limits(T, tol)
    if why:
        return Verdict(REJECT, why)
    dev_m, dev_deg = deviation(T, predicted)
    if dev_m > tol.dev_m or dev_deg > tol.dev_deg:
        return Verdict(LARGE, f"{dev_m:.2f} m / {dev_deg:.1f} deg away from the motion model's prediction over "
                              f"{tol.dt:.2f} s (tolerance {tol.dev_m:.2f} m / {tol.dev_deg:.1f} deg)",
                       dev_m, dev_deg)
    return Verdict(ACCEPT, "", dev_m, dev_deg)


def closure(c: OdometryConfig, candidate: np.ndarray, direct: RegistrationResult,
            onward: RegistrationResult) -> str:
    """Reason the triangle anchor -> candidate -> next does not close, else ''.

    candidate: C = T_anchor_candidate; direct: D, next frame onto the anchor; onward: M, next frame onto the
    candidate frame. Tolerance: three results' noise, 3 x the base tolerances."""
    if not direct.success:
        return f"the next frame did not register onto the anchor ({direct.reason})"
    if not onward.success:
        return f"the next frame did not register onto the candidate ({onward.reason})"
    dev_m, dev_deg = deviation(direct.T_target_source, candidate @ onward.T_target_source)
    if dev_m > 3.0 * c.base_translation_m or dev_deg > 3.0 * c.base_rotation_deg:
        return (f"anchor -> next disagrees with anchor -> candidate -> next by {dev_m:.2f} m / {dev_deg:.1f} deg "
                f"(tolerance {3.0 * c.base_translation_m:.2f} m / {3.0 * c.base_rotation_deg:.1f} deg)")
    return ""
