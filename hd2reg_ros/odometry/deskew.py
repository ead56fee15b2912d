"""Deskew: a motion-distorted sweep moved into the sensor frame at its stamp, with the constant-velocity model.

A spinning (or scanning) LiDAR measures each point in its own frame at the point's firing time; a driver labels
the whole sweep with one stamp and frame. With the motion model's twist xi (body frame, per second, the motion
from one frame's stamp to the next: ``T_t0_t1 = exp((t1 - t0) xi)``; its ``deskew_twist``, smoothed over ~0.15 s,
see :mod:`.motion_model`), the sensor at ``tau`` seconds after the stamp
sits at ``exp(tau xi)`` in the frame at the stamp, so a point p measured then is

    p_stamp = exp(tau xi) @ p

(per point, the exact SE(3) exponential: :func:`hd2reg_ros.geometry.twist.exp_scaled_apply`). KISS-ICP deskews
with the
same constant-velocity model from the last motion, but to the sweep's end, on stamps min-max normalised to
[0, 1]; here the times stay seconds relative to the header stamp, so the target is the stamp's pose (whatever
instant of the sweep the driver stamps: a negative tau, before the stamp, moves back in time) and the result is
the pose the odometry publishes for that stamp, without a rescaling that breaks on a sweep whose times are all
equal. With the true twist the result is exact (test/test_deskew.py: to a few micrometres on a synthetic sweep).

``preprocess.deskew`` decides per frame (:meth:`Deskew.apply`): ``auto`` deskews a cloud that has per-point
times, ``on`` requires them (a frame without is rejected with the reason, never processed distorted), ``off``
ignores them. Times that do not fit the cloud (count, non-finite, beyond :data:`MAX_OFFSET_NS` from the stamp)
reject the frame in ``auto`` and ``on`` alike: a wrong time would move points to wrong places without a sign.
Until the motion model knows a velocity (the first frames) there is nothing to deskew with: the frame is used as
it is and counted (``no_velocity``), and ``waiting`` tells the tracker, which deskews those frames once the first
motion has given a velocity (``late_deskewed``): a map or an anchor left distorted would bias every frame tracked
against it (0.3 m on a 15 m/s drive, test/test_deskew.py).
"""

from __future__ import annotations

import numpy as np

from ..geometry.twist import exp_scaled_apply

MODES = ("auto", "on", "off")
MAX_OFFSET_NS = 1_000_000_000
"""Per-point times farther than this from the stamp are not one sweep's (ns); the decoder reads no farther."""


def deskew(xyz: np.ndarray, point_times_ns: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Move each point to the sensor frame at the stamp: ``exp(tau_k twist) @ p_k``.

    xyz: (N, 3) sensor frame at each point's own time; point_times_ns: (N,) ns after the stamp (negative: before);
    twist: (6,) body-frame (v [m/s], omega [rad/s]). Returns (N, 3) float64 in the sensor frame at the stamp.
    """
    return exp_scaled_apply(twist, np.asarray(point_times_ns, dtype=np.float64) * 1e-9, xyz)


class Deskew:
    """The per-frame policy of ``preprocess.deskew`` and its counts (``counts``: deskewed frames, frames without
    times under ``auto``, frames with times but no velocity yet, rejected frames)."""

    def __init__(self) -> None:
        self.counts = {"deskewed": 0, "without_times": 0, "no_velocity": 0, "late_deskewed": 0, "rejected": 0}
        self.waiting = False  # the last frame applied had times but no velocity to deskew with

    def apply(self, mode: str, xyz: np.ndarray, point_times_ns: np.ndarray | None,
              twist: np.ndarray | None) -> np.ndarray:
        """The cloud to use: deskewed, or as given. Raises ValueError with the reason to reject the frame.

        mode: ``auto`` | ``on`` | ``off``; xyz: (N, 3) sensor frame; point_times_ns: (N,) ns after the stamp, or
        None; twist: the motion model's (6,) velocity, or None while unknown.
        """
        if mode not in MODES:
            raise ValueError(f"preprocess.deskew must be one of {MODES}, got {mode!r}")
        self.waiting = False
        xyz_arr = np.asarray(xyz)
        if mode == "off" or xyz_arr.ndim != 2 or xyz_arr.shape[-1] != 3:
            return xyz  # a malformed array is the cleaning's to reject, with its own reason
        if point_times_ns is None:
            if mode == "on":
                self.counts["rejected"] += 1
                raise ValueError("preprocess.deskew is 'on' but the cloud has no per-point times "
                                 "(a time field t/time/timestamp/time_stamp/offset_time, or point_times/)")
            self.counts["without_times"] += 1
            return xyz
        why = _check(xyz, point_times_ns)
        if why:
            self.counts["rejected"] += 1
            raise ValueError(f"per-point times unusable for deskew: {why}")
        if twist is None:
            self.counts["no_velocity"] += 1
            self.waiting = True
            return xyz
        self.counts["deskewed"] += 1
        return deskew(xyz, point_times_ns, twist)

    def late(self, xyz: np.ndarray, point_times_ns: np.ndarray, twist: np.ndarray) -> np.ndarray:
        """A frame applied while ``waiting``, deskewed now that the first motion gave a velocity (counted)."""
        self.counts["late_deskewed"] += 1
        return deskew(xyz, point_times_ns, twist)


def _check(xyz: np.ndarray, point_times_ns: np.ndarray) -> str:
    """Why the times do not fit the cloud ("" when they do)."""
    times = np.asarray(point_times_ns)
    if times.ndim != 1 or len(times) != len(xyz):
        return f"{times.size} times for {len(xyz)} points"
    if times.dtype.kind not in "iuf":
        return f"times of dtype {times.dtype} are not numbers"
    if len(times) == 0:
        return ""
    if not np.isfinite(times).all():
        return f"{int((~np.isfinite(times)).sum())} non-finite times"
    worst = float(np.abs(times.astype(np.float64)).max())
    if worst > MAX_OFFSET_NS:
        return f"a time {worst * 1e-9:.3f} s from the stamp, beyond {MAX_OFFSET_NS * 1e-9:g} s"
    return ""
