"""Road centrelines and the sensor's trajectories through the synthetic world: a vehicle's drive and a person's
walk with a hand-held sensor.

World frame: x, y horizontal, z up. The vehicle's LiDAR frame: x forward, y left, z up.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

HeightFn = Callable[[np.ndarray], np.ndarray]
"""(N, 2) world xy -> (N,) ground height z."""
GradientFn = Callable[[np.ndarray], np.ndarray]
"""(N, 2) world xy -> (N, 2) ground gradient (dz/dx, dz/dy)."""


class Polyline:
    """Planar curve through (M, 2) world xy vertices, parametrised by arc length s in metres."""

    def __init__(self, xy: np.ndarray) -> None:
        self.xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if len(self.xy) < 2:
            raise ValueError("a polyline needs at least 2 vertices")
        seg = np.diff(self.xy, axis=0)
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
        seg_heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        # Vertex heading: mean of the adjacent segments (ends take their only segment).
        self._heading = np.concatenate([seg_heading[:1], 0.5 * (seg_heading[:-1] + seg_heading[1:]),
                                        seg_heading[-1:]])

    @property
    def length(self) -> float:
        """Arc length in metres."""
        return float(self.s[-1])

    def position(self, s: np.ndarray) -> np.ndarray:
        """(K,) arc lengths -> (K, 2) world xy (linear between vertices)."""
        s = np.asarray(s, dtype=np.float64)
        return np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])], axis=-1)

    def heading(self, s: np.ndarray) -> np.ndarray:
        """(K,) arc lengths -> (K,) tangent heading in radians (unwrapped, smooth between vertices)."""
        return np.interp(np.asarray(s, dtype=np.float64), self.s, self._heading)

    def offset(self, s: np.ndarray, lateral: np.ndarray | float) -> np.ndarray:
        """(K,) arc lengths, lateral offsets (left positive) -> (K, 2) world xy."""
        h = self.heading(s)
        left = np.stack([-np.sin(h), np.cos(h)], axis=-1)
        return self.position(s) + np.asarray(lateral, dtype=np.float64)[..., None] * left

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) world xy -> arc length s (N,) of the nearest point on the curve and signed distance (N,) to it
        (left positive), both float64.

        The exact nearest point on the two segments beside the nearest vertex, so both are continuous in xy (a
        heightfield built on them has no steps where the nearest vertex changes). Beyond the ends s is clamped.
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if getattr(self, "_tree", None) is None:
            self._tree = cKDTree(self.xy)
        j = self._tree.query(xy)[1]
        best_d = np.full(len(xy), np.inf)
        best_s = np.zeros(len(xy))
        best_lat = np.zeros(len(xy))
        for a in (np.maximum(j - 1, 0), np.minimum(j, len(self.xy) - 2)):  # segment a runs from vertex a to a + 1
            p0, seg = self.xy[a], self.xy[a + 1] - self.xy[a]
            length = np.linalg.norm(seg, axis=1)
            u = np.clip(np.einsum("ij,ij->i", xy - p0, seg) / length**2, 0.0, 1.0)
            rel = xy - (p0 + u[:, None] * seg)
            d = np.linalg.norm(rel, axis=1)
            cross = seg[:, 0] * (xy[:, 1] - p0[:, 1]) - seg[:, 1] * (xy[:, 0] - p0[:, 0])
            better = d < best_d
            best_d = np.where(better, d, best_d)
            best_s = np.where(better, self.s[a] + u * length, best_s)
            best_lat = np.where(better, np.where(cross >= 0.0, d, -d), best_lat)
        return best_s, best_lat


def road_centreline(rng: np.random.Generator, length_m: float, step_m: float = 0.5,
                    max_curvature: float = 1.0 / 40.0, knot_spacing_m: tuple[float, float] = (30.0, 90.0),
                    straight_prob: float = 0.4, max_turn_deg: float = 45.0,
                    max_heading_deg: float = 80.0) -> np.ndarray:
    """Random clothoid-like road centreline (curvature piecewise linear in arc length).

    Curvature knots are straight (0) with probability ``straight_prob`` or bend with radius >= 1/max_curvature;
    each knot interval turns by at most ``max_turn_deg`` and the heading stays within ``max_heading_deg`` of
    the initial one, so the road never doubles back onto itself. Starts at the origin, random initial heading.

    Returns:
        (M, 2) float64 world xy, vertices every ``step_m`` metres of arc length.
    """
    knots_s, knots_k, headings = [0.0], [0.0], [0.0]
    while knots_s[-1] < length_m:
        ds = rng.uniform(*knot_spacing_m)
        k_prev, h_prev = knots_k[-1], headings[-1]
        k = 0.0 if rng.random() < straight_prob else rng.choice([-1.0, 1.0]) * rng.uniform(1.0 / 300.0,
                                                                                            max_curvature)
        # Keep the interval's turn (k_prev + k) / 2 * ds inside the turn and heading limits.
        lo = max(-np.radians(max_turn_deg), -np.radians(max_heading_deg) - h_prev)
        hi = min(np.radians(max_turn_deg), np.radians(max_heading_deg) - h_prev)
        k = float(np.clip(k, max(2.0 * lo / ds - k_prev, -max_curvature), min(2.0 * hi / ds - k_prev, max_curvature)))
        knots_s.append(knots_s[-1] + ds)
        knots_k.append(k)
        headings.append(h_prev + 0.5 * (k_prev + k) * ds)
    s = np.arange(0.0, length_m + 0.5 * step_m, step_m)
    curvature = np.interp(s, knots_s, knots_k)
    heading = rng.uniform(-np.pi, np.pi) + np.concatenate(
        [[0.0], np.cumsum(0.5 * (curvature[1:] + curvature[:-1]) * np.diff(s))])
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    return np.concatenate([np.zeros((1, 2)), np.cumsum(0.5 * (direction[1:] + direction[:-1])
                                                       * np.diff(s)[:, None], axis=0)])


def _smooth_noise(rng: np.random.Generator, x: np.ndarray, amplitude: float, periods: tuple[float, float],
                  terms: int = 2) -> np.ndarray:
    """Sum of ``terms`` random-phase sinusoids over x with periods in ``periods``; |value| <= amplitude."""
    out = np.zeros_like(x, dtype=np.float64)
    for _ in range(terms):
        out += np.sin(2.0 * np.pi * x / rng.uniform(*periods) + rng.uniform(0.0, 2.0 * np.pi))
    return amplitude / terms * out


def vehicle_trajectory(path_xy: np.ndarray, frames: int, rng: np.random.Generator,
                       height_fn: HeightFn | None = None, gradient_fn: GradientFn | None = None,
                       rate_hz: float = 10.0, speed_range: tuple[float, float] = (5.0, 15.0),
                       sensor_height: float = 1.73, lane_offset: float = -1.75,
                       end_margin_m: float = 40.0, tilt_noise_deg: float = 0.15,
                       body_mount: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """LiDAR poses of a vehicle driving along the road at ``rate_hz``.

    Speed varies smoothly (monotone spline through a knot every 4 s, inside ``speed_range``); the vehicle
    keeps to the right lane (``lane_offset`` metres left of the centreline, i.e. negative = right) with a
    slow +-0.15 m wander; yaw follows the driven path's tangent; pitch and roll follow the ground slope plus
    a small suspension sway of up to ``tilt_noise_deg``; z is the ground height plus ``sensor_height``.
    The start is drawn so the whole drive stays ``end_margin_m`` away from both road ends.

    Args:
        path_xy: (M, 2) road centreline, world frame.
        height_fn, gradient_fn: ground height / gradient; None means flat ground at z = 0.
        body_mount: the sensor sits ``sensor_height`` along the vehicle's own z axis above the road contact point
            (a roof mount: on a 9 % climb it sits 15 cm behind the contact point), not straight above it. Worth
            it on rough terrain; off by default so gentle drives stay as they were.
    Returns:
        poses (N, 4, 4) float64 T_world_lidar, times_ns (N,) int64 starting at 0.
    """
    path, t, s = _along_path(path_xy, frames, rate_hz, rng, speed_range, 4.0, end_margin_m, "drive")

    wander_phase = rng.uniform(0.0, 2.0 * np.pi, size=2)
    wander_period = rng.uniform(60.0, 150.0, size=2)

    def lateral_at(q: np.ndarray) -> np.ndarray:
        """Lateral offset (left positive) at arc lengths q: lane plus a slow +-0.15 m wander."""
        wander = np.sin(2.0 * np.pi * q[..., None] / wander_period + wander_phase).sum(axis=-1)
        return lane_offset + 0.075 * wander

    xy = path.offset(s, lateral_at(s))
    h = 0.25  # central difference along the driven path for its tangent
    tangent = path.offset(s + h, lateral_at(s + h)) - path.offset(s - h, lateral_at(s - h))
    yaw = np.arctan2(tangent[:, 1], tangent[:, 0])

    if height_fn is None:
        z = np.zeros(frames)
        grad = np.zeros((frames, 2))
    else:
        z = height_fn(xy)
        grad = gradient_fn(xy) if gradient_fn is not None else np.zeros((frames, 2))
    forward = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    left = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    # R_y(pitch) sends x to (cos, 0, -sin): nose up on a climb means negative pitch; R_x(roll) lifts +y.
    pitch = -np.arctan((grad * forward).sum(axis=1))
    roll = np.arctan((grad * left).sum(axis=1))
    tilt = np.radians(tilt_noise_deg)
    pitch = pitch + _smooth_noise(rng, t, tilt, (1.0, 4.0))
    roll = roll + _smooth_noise(rng, t, tilt, (1.0, 4.0))

    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()
    if body_mount:
        poses[:, :3, 3] = np.column_stack([xy, z]) + sensor_height * poses[:, :3, 2]
    else:
        poses[:, :2, 3] = xy
        poses[:, 2, 3] = z + sensor_height
    times_ns = np.round(np.arange(frames) * (1e9 / rate_hz)).astype(np.int64)
    return poses, times_ns


def vibrate(poses: np.ndarray, times_ns: np.ndarray, rng: np.random.Generator, tilt_deg: float = 0.25,
            bounce_m: float = 0.015) -> np.ndarray:
    """Body vibration of a vehicle: the poses (N, 4, 4) T_world_lidar with a small fast roll, pitch and z jitter
    applied in the body frame, ``T @ [R_x(roll) R_y(pitch) | (0, 0, dz)]``; returns new poses, the input intact.

    Each channel is a sum of random-phase sinusoids of times_ns (N,): two suspension modes at 1-3 Hz and one
    wheel-hop / engine term at 8-14 Hz (a fifth of the amplitude), so |roll|, |pitch| <= ``tilt_deg`` and |dz| <=
    ``bounce_m``. At 10 Hz frames the fast term aliases into frame-to-frame jitter: that is the point, since a
    tracker's constant-velocity prediction cannot follow it. The vibrated pose is the ground truth.
    """
    poses = np.asarray(poses, dtype=np.float64)
    t = np.asarray(times_ns, dtype=np.float64) * 1e-9

    def channel(amplitude: float) -> np.ndarray:
        slow = _smooth_noise(rng, t, 0.8 * amplitude, (1.0 / 3.0, 1.0), terms=2)
        return slow + _smooth_noise(rng, t, 0.2 * amplitude, (1.0 / 14.0, 1.0 / 8.0), terms=1)

    tilt = np.radians(tilt_deg)
    roll, pitch, dz = channel(tilt), channel(tilt), channel(bounce_m)
    jitter = np.tile(np.eye(4), (len(poses), 1, 1))
    jitter[:, :3, :3] = Rotation.from_euler("XY", np.stack([roll, pitch], axis=1)).as_matrix()
    jitter[:, 2, 3] = dz
    return poses @ jitter


def _along_path(path_xy: np.ndarray, frames: int, rate_hz: float, rng: np.random.Generator,
                speed_range: tuple[float, float], knot_every_s: float, end_margin_m: float,
                what: str) -> tuple[Polyline, np.ndarray, np.ndarray]:
    """(the path, times t (N,) s, arc lengths s (N,)) of a motion of ``frames`` frames along the (M, 2) path whose
    speed varies smoothly inside ``speed_range`` (a monotone spline through a random speed every ``knot_every_s``:
    pchip, no overshoot), its start drawn so that the whole motion stays ``end_margin_m`` away from both ends."""
    if frames < 1:
        raise ValueError("frames must be >= 1")
    path = Polyline(path_xy)
    t = np.arange(frames) / rate_hz
    knot_t = np.arange(0.0, t[-1] + 2.0 * knot_every_s, knot_every_s)
    speed = PchipInterpolator(knot_t, rng.uniform(*speed_range, size=len(knot_t)))(t)
    travelled = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t))])
    room = path.length - 2.0 * end_margin_m - travelled[-1]
    if room < 0:
        raise ValueError(f"road of {path.length:.0f} m is too short for a {travelled[-1]:.0f} m {what} "
                         f"with {end_margin_m:.0f} m margins")
    return path, t, end_margin_m + rng.uniform(0.0, room) + travelled


def handheld_trajectory(path_xy: np.ndarray, frames: int, rng: np.random.Generator,
                        height_fn: HeightFn | None = None, rate_hz: float = 10.0,
                        speed_range: tuple[float, float] = (0.8, 1.8), sensor_height: float = 1.4,
                        lateral: float = -1.0, end_margin_m: float = 40.0, max_look_deg: float = 60.0,
                        look_interval_s: tuple[float, float] = (0.8, 2.5), max_tilt_deg: float = 8.0,
                        bob_m: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """LiDAR poses of a person walking along the road with the sensor in hand, at ``rate_hz``.

    The walker keeps ``lateral`` metres left of the centreline (negative = right; -1 m is inside the road of every
    style, away from the parked cars and the kerb) at a walking speed varying smoothly in ``speed_range``. Unlike a
    vehicle the sensor does not point along the path: the person looks around, the heading offset from the path
    jumping to a new value in +-``max_look_deg`` every ``look_interval_s`` (a monotone spline between them, so the
    turns are fast, well over 100 deg/s, and never overshoot), the hand sways the sensor in pitch and roll by up to
    ``max_tilt_deg`` (periods 0.6-3 s), and the steps bob it by ``bob_m`` at ~1.8 Hz. Height: the ground plus
    ``sensor_height``; the tilt does not follow the ground slope (a hand levels itself on a slope).

    Returns:
        poses (N, 4, 4) float64 T_world_lidar, times_ns (N,) int64 starting at 0.
    """
    path, t, s = _along_path(path_xy, frames, rate_hz, rng, speed_range, 3.0, end_margin_m, "walk")
    xy = path.offset(s, np.full(frames, lateral) + _smooth_noise(rng, t, 0.2, (5.0, 15.0)))

    n_looks = int(t[-1] / look_interval_s[0]) + 2  # enough look changes to cover the walk
    look_t = np.concatenate([[0.0], np.cumsum(rng.uniform(*look_interval_s, size=n_looks))])
    look = rng.uniform(-1.0, 1.0, size=len(look_t)) * np.radians(max_look_deg)
    look[0] *= 0.5  # start roughly along the path
    yaw = path.heading(s) + PchipInterpolator(look_t, look)(t)
    tilt = np.radians(max_tilt_deg)
    pitch = _smooth_noise(rng, t, tilt, (0.6, 3.0), terms=3)
    roll = _smooth_noise(rng, t, tilt, (0.6, 3.0), terms=3)
    step_hz = rng.uniform(1.6, 2.0)
    bob = bob_m * np.sin(2.0 * np.pi * step_hz * t + rng.uniform(0.0, 2.0 * np.pi))

    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()
    poses[:, :2, 3] = xy
    poses[:, 2, 3] = (np.zeros(frames) if height_fn is None else height_fn(xy)) + sensor_height + bob
    times_ns = np.round(np.arange(frames) * (1e9 / rate_hz)).astype(np.int64)
    return poses, times_ns
