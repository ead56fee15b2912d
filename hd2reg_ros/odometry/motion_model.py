"""The motion model in time: a constant body-frame twist estimated from header stamps.

Every time-dependent number of the odometry lives here: the velocity (m/s, rad/s), the prediction over an
interval, the absolute limits (max speed / angular rate times the interval), the tolerance of a measurement
around the prediction and the bridging horizon. Nothing here counts frames, so a dropped frame, a node that
answers a 10 Hz sensor at 1 Hz, or ``odometry.step`` K change nothing but the interval ``dt``.

Prediction: constant twist xi (body frame, per second) through the SE(3) exponential, so a vehicle turning at a
constant yaw rate is predicted on its arc, not on the chord of the last step scaled up (over a 2 s gap at
15 m/s and 10 deg/s the chord is ~5 m off the arc).

Tolerance of a measured motion around the prediction over ``dt`` seconds from the anchor (the last accepted
frame), for translation (acceleration bound ``a``) and, with the angular-acceleration bound ``alpha``, rotation:

    tol(dt) = min(base * (1 + dt / dt_v) + bound * (dt^2 / 2 + dt * lag), cap)

- ``base``: the registration noise of one result; the twist is one result over its interval ``dt_v``, so its
  noise carried over ``dt`` is ``base * dt / dt_v``.
- The twist is the mean over its interval, i.e. the velocity at the interval's midpoint ``t_v``; ``lag`` =
  anchor stamp - ``t_v`` (half the last interval normally, more after a re-anchor). If the velocity changes by
  at most ``bound`` per second, the displacement over [t_a, t_a + dt] departs from the constant-twist prediction
  by at most ``bound * integral (s - t_v) ds = bound * (dt^2 / 2 + dt * lag)``.
- ``cap``: beyond this the result is a *large correction* that the tracker accepts only after its cross-check
  (see :mod:`.odometry`), whatever the interval.

So the tolerance grows with dt only as the bounded acceleration (and the velocity's own noise) allow, and never
beyond the cap.

Adaptive part (as KISS-ICP adapts its threshold to the model's recent deviations): the tolerance is at least
``ADAPT_K`` times a running mean of how far the accepted motions departed from their predictions (weight
``ADAPT_WEIGHT``; each sample clipped to the tolerance it was judged by, so a confirmed large correction does not
inflate it), and at most ``ADAPT_MAX`` times the formula's value. On a smooth drive the formula dominates and
nothing changes; on ramps with body vibration (0.7-1.1 deg in 0.1 s where the formula allows 0.65) the frames are
tracked instead of bridged.

The deskew (:mod:`.deskew`) uses ``deskew_twist``, the twist smoothed over time (weight of a new measurement over
``dt``: ``1 - exp(-dt / DESKEW_SMOOTHING_S)``, about one half at 10 Hz), not the last one: a deskew with the last
frame's velocity closes a loop (its velocity error bends the next sweep, whose registration errs the other way)
that on the 15 m/s benchmark drive oscillated frame to frame and grew until tracking failed (roll rate +-1 -> +-9
deg/s within 40 frames, 39 of 200 frames off the tracking path); smoothed, the loop gain is below one. A sweep
whose own twist was measured on the map (``observe_sweep``, :mod:`.sweep_twist`) sets both twists unsmoothed:
that measurement does not pass through the pose it deskews.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import OdometryConfig
from ..geometry.se3 import rotation_angle_deg

DESKEW_SMOOTHING_S = 0.15
ADAPT_K = 3.0
ADAPT_WEIGHT = 0.2
ADAPT_MAX = 2.0
"""Time constant of ``MotionModel.deskew_twist`` (s; module docstring)."""


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _left_jacobian(phi: np.ndarray) -> np.ndarray:
    """V(phi) of the SE(3) exponential: t = V rho."""
    theta = float(np.linalg.norm(phi))
    K = _hat(phi)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * K
    return (np.eye(3) + (1.0 - np.cos(theta)) / theta**2 * K
            + (theta - np.sin(theta)) / theta**3 * K @ K)


def se3_log(T: np.ndarray) -> np.ndarray:
    """(6,) twist (rho, phi) with exp(twist) = T."""
    phi = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    rho = np.linalg.solve(_left_jacobian(phi), T[:3, 3])
    return np.concatenate([rho, phi])


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(4, 4) transform of the twist (rho, phi)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(xi[3:]).as_matrix()
    T[:3, 3] = _left_jacobian(xi[3:]) @ xi[:3]
    return T


def deviation(T: np.ndarray, predicted: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) between a measured motion and a predicted one (both T_anchor_frame)."""
    return (float(np.linalg.norm(T[:3, 3] - predicted[:3, 3])),
            rotation_angle_deg(predicted[:3, :3].T @ T[:3, :3]))


@dataclass
class Tolerance:
    """How far a measured motion may depart from the prediction, and the absolute limits, over one interval."""

    dt: float  # seconds from the anchor
    dev_m: float
    dev_deg: float
    max_m: float  # max speed x dt
    max_deg: float  # max angular rate x dt


class MotionModel:
    """Constant twist from header stamps. State: the twist (per second), its reference time and interval."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.twist: np.ndarray | None = None  # (6,) body-frame (v [m/s], omega [rad/s])
        self.t_ref_ns: int | None = None  # midpoint of the interval the twist was measured over
        self.interval_s: float = 0.0  # length of that interval
        self.deskew_twist: np.ndarray | None = None  # the twist smoothed over time, for the deskew
        self.recent_dev = (0.0, 0.0)  # running mean (m, deg) of accepted motions' departure from the prediction
        self._formula: tuple[float, float] | None = None

    @property
    def known(self) -> bool:
        return self.twist is not None

    def update(self, T_motion: np.ndarray, t0_ns: int, t1_ns: int) -> None:
        """A measured motion T_t0_t1 between two stamps becomes the twist."""
        dt = (t1_ns - t0_ns) * 1e-9
        if dt <= 0.0:
            raise ValueError("an interval must be positive")
        if self.twist is not None and self._formula is not None:
            dev_m, dev_deg = deviation(T_motion, self.predict(dt))
            tol_m, tol_deg = self._formula
            m, d = self.recent_dev
            self.recent_dev = ((1 - ADAPT_WEIGHT) * m + ADAPT_WEIGHT * min(dev_m, tol_m),
                               (1 - ADAPT_WEIGHT) * d + ADAPT_WEIGHT * min(dev_deg, tol_deg))
        self.twist = se3_log(T_motion) / dt
        self.t_ref_ns = (t0_ns + t1_ns) // 2
        self.interval_s = dt
        if self.deskew_twist is None:
            self.deskew_twist = self.twist.copy()
        else:
            weight = 1.0 - np.exp(-dt / DESKEW_SMOOTHING_S)
            self.deskew_twist = weight * self.twist + (1.0 - weight) * self.deskew_twist

    def observe_sweep(self, twist: np.ndarray, stamp_ns: int, sweep_s: float) -> None:
        """A sweep's own twist (measured over the ``sweep_s`` after its stamp, :mod:`.sweep_twist`) becomes the
        twist: it spans the interval the next frame is predicted over, where the motion between the last two
        stamps lags it by one sweep (a hand's turn changes its rate by tens of deg/s in that time). Unsmoothed for
        the deskew too: it is measured on the sweep itself, not through the pose it deskews."""
        self.twist = np.asarray(twist, dtype=np.float64).copy()
        self.t_ref_ns = int(stamp_ns + 0.5 * sweep_s * 1e9)
        self.interval_s = float(sweep_s)
        self.deskew_twist = self.twist.copy()

    def twist_of(self, T_motion: np.ndarray, dt: float) -> np.ndarray:
        return se3_log(T_motion) / dt

    def predict(self, dt: float, twist: np.ndarray | None = None) -> np.ndarray:
        """T_anchor_frame predicted over ``dt`` seconds (identity while no twist is known)."""
        xi = self.twist if twist is None else twist
        return np.eye(4) if xi is None else se3_exp(xi * dt)

    def tolerance(self, c: OdometryConfig, anchor_ns: int, dt: float) -> Tolerance:
        """Deviation tolerance and absolute limits for a motion over ``dt`` s measured from the anchor stamp."""
        max_m = c.max_speed_mps * dt + c.base_translation_m
        max_deg = c.max_angular_rate_dps * dt + c.base_rotation_deg
        if self.twist is None:  # nothing to predict from: only the absolute limits apply
            return Tolerance(dt, max_m, max_deg, max_m, max_deg)
        lag = max(0.0, (anchor_ns - self.t_ref_ns) * 1e-9)
        growth = 0.5 * dt * dt + dt * lag
        noise = 1.0 + dt / max(self.interval_s, 1e-3)
        dev_m = min(c.base_translation_m * noise + c.max_accel_mps2 * growth, c.max_deviation_m)
        dev_deg = min(c.base_rotation_deg * noise + c.max_angular_accel_dps2 * growth, c.max_deviation_deg)
        self._formula = (dev_m, dev_deg)  # what the next accepted motion was judged by (its sample's clip)
        dev_m = min(max(dev_m, ADAPT_K * self.recent_dev[0]), ADAPT_MAX * dev_m, c.max_deviation_m)
        dev_deg = min(max(dev_deg, ADAPT_K * self.recent_dev[1]), ADAPT_MAX * dev_deg, c.max_deviation_deg)
        return Tolerance(dt, dev_m, dev_deg, max_m, max_deg)

    @staticmethod
    def within_horizon(c: OdometryConfig, dt: float) -> bool:
        """Whether a prediction ``dt`` s past the last accepted frame may still be published as bridged."""
        return dt <= c.max_bridge_sec
