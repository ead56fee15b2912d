"""LiDAR scan patterns that ray-cast a :class:`~.scene.Scene`: spinning multi-beam sensors (Velodyne, Ouster) and
Livox-style non-repetitive ones.

Sensor frame: x forward, y left, z up, origin at the optical centre. Every ray has a firing time in
[0, ``period_s``) after the sweep's start (``scan_timed``). Without a twist a scan is cast from one pose (no motion
distortion), so the pose of a scan is exact ground truth for every point in it. With a twist (``scan_timed(...,
twist=xi)``, the sensor moving during the sweep) each ray is cast from the pose at its own firing time tau,
``T_world_lidar @ exp(tau xi)``, and its point is returned as the sensor measures it: direction x range in the
sensor frame *at tau*. A driver labels that sweep with one frame and stamp, which is the motion distortion;
``exp(tau xi) @ p`` is the point in the frame at the sweep's start, exactly. Patterns:

- ``spinning``: ``n_beams`` lasers evenly spaced in elevation, ``azimuth_steps`` firings per revolution (one
  revolution per period), a random azimuth phase per revolution; a firing's time is its azimuth step.
- ``rosette`` (Livox Avia-like): a Risley-prism pair deflects each of ``n_beams`` emitters by the sum of two
  counter-rotating vectors of incommensurate rates, which traces a rosette that never repeats; ``points_per_frame``
  firings per period inside a circular field of view of ``fov_deg`` around +x. Each frame starts at a random time
  of the pattern, so successive frames cover different petals and coverage grows with integration time.
- ``oscillating`` (Livox Mid-360-like): 360 deg in azimuth (one turn per period) with the elevation swept
  non-repetitively between ``elev_min_deg`` and ``elev_max_deg`` by two incommensurate sinusoids.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the scene (and open3d) only where a scan is cast: the CLI lists the presets without them
    from .actors import Traffic
    from .scene import Scene


@dataclass(frozen=True)
class SensorModel:
    """A spinning LiDAR with ``n_beams`` lasers evenly spaced in elevation.

    Attributes:
        name: preset name.
        n_beams: number of lasers (rings).
        elev_max_deg, elev_min_deg: elevation of the top and bottom beam (degrees, up positive).
        azimuth_steps: firings per revolution.
        min_range, max_range: returns outside [min_range, max_range] metres (after noise) are dropped.
        range_noise_sigma: Gaussian range noise along the ray, metres.
        dropout: probability that a return is lost (independent per ray).
        mount_height: height of the optical centre above the ground, metres.
        azimuth_jitter: start each revolution at a random azimuth phase (within one step), as a free-running
            spinning sensor does; the ring elevations stay fixed.
        intensity_noise_sigma: additive Gaussian noise on intensity before clipping to [0, 1].
    """

    name: str
    n_beams: int
    elev_max_deg: float
    elev_min_deg: float
    azimuth_steps: int
    min_range: float
    max_range: float
    range_noise_sigma: float
    dropout: float
    mount_height: float = 1.73
    azimuth_jitter: bool = True
    intensity_noise_sigma: float = 0.02
    pattern: str = "spinning"  # 'spinning' | 'rosette' | 'oscillating' (module docstring)
    points_per_frame: int = 0  # firings per period of the non-repetitive patterns
    fov_deg: float = 0.0  # rosette: full angle of the circular field of view
    period_s: float = 0.1  # one revolution / one integration window

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise ValueError(f"pattern must be one of {PATTERNS}, got {self.pattern!r}")
        if self.pattern != "spinning" and self.points_per_frame < 1:
            raise ValueError(f"a {self.pattern} pattern needs points_per_frame >= 1")
        if self.pattern == "rosette" and not 0.0 < self.fov_deg < 180.0:
            raise ValueError(f"a rosette needs 0 < fov_deg < 180, got {self.fov_deg}")

    @property
    def elevations_deg(self) -> np.ndarray:
        """(n_beams,) beam elevations in degrees, top beam first."""
        return np.linspace(self.elev_max_deg, self.elev_min_deg, self.n_beams)

    def ray_directions(self, azimuth_offset: float = 0.0) -> np.ndarray:
        """(n_beams * azimuth_steps, 3) float64 unit directions in the sensor frame.

        Beam-major (ring by ring, top first, as KITTI stores scans); within a ring the azimuth starts behind
        the sensor and turns clockwise seen from above, as a Velodyne spins.
        """
        c, s = np.cos(azimuth_offset), np.sin(azimuth_offset)
        return _base_directions(self) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T

    def rays(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One frame's rays: (M, 3) unit directions in the sensor frame and (M,) firing times in [0, period_s)."""
        if self.pattern == "spinning":
            phase = rng.uniform(0.0, 2.0 * np.pi / self.azimuth_steps) if self.azimuth_jitter else 0.0
            steps = np.arange(self.azimuth_steps) / self.azimuth_steps * self.period_s
            return self.ray_directions(-phase), np.tile(steps, self.n_beams)
        t = np.arange(self.points_per_frame) / self.points_per_frame * self.period_s
        start = rng.uniform(0.0, _PATTERN_SPAN_S)  # where in its never-repeating path this frame begins
        if self.pattern == "rosette":
            return _rosette(self, start + t), t
        return _oscillating(self, start + t), t

    def scan(self, scene: Scene, T_world_lidar: np.ndarray,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Ray-cast one frame from pose ``T_world_lidar`` (4, 4).

        Returns:
            xyz (N, 3) float64 in the sensor frame, intensity (N,) float32 in [0, 1]
            (triangle reflectance x |cos incidence| + noise).
        """
        xyz, intensity, _ = self.scan_timed(scene, T_world_lidar, rng)
        return xyz, intensity

    def scan_timed(self, scene: Scene, T_world_lidar: np.ndarray, rng: np.random.Generator,
                   twist: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``scan`` plus each point's firing time (N,) float64 in [0, period_s) after the frame's start.

        twist: None (every ray from ``T_world_lidar``) or (6,) body-frame twist (v [m/s], omega [rad/s]) of the
        sensor during the sweep: a ray fired at tau leaves from ``T_world_lidar @ exp(tau * twist)`` and its point
        is in the sensor frame at tau (module docstring). The firing times are whole nanoseconds then, so that the
        times stored with the scan are the exact ones the rays were cast at.
        """
        xyz, intensity, times, _ = self._scan(scene, T_world_lidar, rng, twist, None, 0.0, 1)
        return xyz, intensity, times

    def scan_labelled(self, scene: Scene, T_world_lidar: np.ndarray, rng: np.random.Generator,
                      traffic: Traffic | None, time_s: float, twist: np.ndarray | None = None,
                      slices: int = 16) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``scan_timed`` of the scene with moving actors in it, plus every point's actor instance id.

        traffic: the actors (:class:`.actors.Traffic`), None for none; time_s: the sweep's start on the drive's
        clock. Without a twist the actors stand where they are at ``time_s``; with one the sweep is cut into
        ``slices`` by firing time and each slice's rays see the actors at its mid time (:mod:`.actors`). Each ray
        keeps the nearer of its static and actor hits.

        Returns:
            xyz (N, 3) float64, intensity (N,) float32, times (N,) float64 as ``scan_timed``; instance (N,) int32:
            0 for the static scene, k + 1 for ``traffic.actors[k]``. With no actor in reach, the first three are
            exactly ``scan_timed``'s for the same generator state.
        """
        return self._scan(scene, T_world_lidar, rng, twist, traffic, float(time_s), int(slices))

    def _scan(self, scene: Scene, T_world_lidar: np.ndarray, rng: np.random.Generator, twist: np.ndarray | None,
              traffic: Traffic | None, time_s: float,
              slices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        import open3d as o3d

        from ...geometry.twist import exp_rt

        T = np.asarray(T_world_lidar, dtype=np.float64)
        dirs, times = self.rays(rng)
        rays = np.empty((len(dirs), 6), dtype=np.float32)
        if twist is None:
            dirs_world = dirs @ T[:3, :3].T
            rays[:, :3] = T[:3, 3]
        else:
            times = np.round(times * 1e9) * 1e-9
            R_tau, t_tau = exp_rt(np.asarray(twist, dtype=np.float64).reshape(1, 6) * times[:, None])
            R_world = T[:3, :3] @ R_tau  # (M, 3, 3): world <- sensor at each ray's firing time
            dirs_world = np.einsum("mij,mj->mi", R_world, dirs)
            rays[:, :3] = t_tau @ T[:3, :3].T + T[:3, 3]
        rays[:, 3:] = dirs_world
        hits = scene.raycasting.cast_rays(o3d.core.Tensor(rays))
        t_hit = hits["t_hit"].numpy()
        actor_hits = None
        if traffic is not None:
            if twist is None:  # one instant: the stamp
                ray_slice, slice_times = np.zeros(len(rays), dtype=np.int64), np.array([time_s])
            else:
                ray_slice = np.minimum((times / self.period_s * slices).astype(np.int64), slices - 1)
                slice_times = time_s + (np.arange(slices) + 0.5) * (self.period_s / slices)
            actor_hits = traffic.cast(rays, ray_slice, slice_times, T[:3, 3], self.max_range)
        if actor_hits is not None:
            nearer = actor_hits.t_hit < t_hit
            t_hit = np.where(nearer, actor_hits.t_hit, t_hit)
        idx = np.flatnonzero(t_hit <= self.max_range + 5.0 * self.range_noise_sigma)  # inf (no hit) fails too
        r = t_hit[idx].astype(np.float64) + rng.normal(0.0, self.range_noise_sigma, size=len(idx))
        keep = (r >= self.min_range) & (r <= self.max_range) & (rng.random(len(idx)) >= self.dropout)
        idx, r = idx[keep], r[keep]

        normals = hits["primitive_normals"].numpy()[idx]
        if actor_hits is None:
            reflectance = scene.reflectance_at(hits["geometry_ids"].numpy()[idx], hits["primitive_ids"].numpy()[idx])
            instance = np.zeros(len(idx), dtype=np.int32)
        else:
            on_actor = nearer[idx]
            normals = np.where(on_actor[:, None], actor_hits.normals[idx], normals)
            reflectance = actor_hits.reflectance[idx].copy()
            static = idx[~on_actor]
            reflectance[~on_actor] = scene.reflectance_at(hits["geometry_ids"].numpy()[static],
                                                          hits["primitive_ids"].numpy()[static])
            instance = np.where(on_actor, actor_hits.instance[idx], 0).astype(np.int32)  # a nearer wall hides it
        cos_incidence = np.abs(np.einsum("ij,ij->i", dirs_world[idx], normals.astype(np.float64)))
        intensity = reflectance * cos_incidence + rng.normal(0.0, self.intensity_noise_sigma, size=len(idx))
        return dirs[idx] * r[:, None], np.clip(intensity, 0.0, 1.0).astype(np.float32), times[idx], instance


PATTERNS = ("spinning", "rosette", "oscillating")
_PATTERN_SPAN_S = 3600.0  # frames start anywhere in an hour of the pattern
# Incommensurate rates [Hz] (ratios of no small integers), so the paths never close: Livox's prisms turn at
# thousands of rpm in opposite directions; the values only need to give petals of a few degrees per 0.1 s.
_ROSETTE_HZ = (77.031, -48.517)
_OSCILLATE_HZ = (1543.7, 977.31)


def _rosette(sensor: SensorModel, t: np.ndarray) -> np.ndarray:
    """Directions of a Risley-prism rosette: each emitter's deflection from +x is the sum of two counter-rotating
    vectors of half the field of view's radius each; emitters sit on a small circle, phase-shifted."""
    half = np.radians(sensor.fov_deg) / 2.0
    k = np.arange(len(t)) % sensor.n_beams  # emitters fire in turn
    offset = 2.0 * np.pi * k / sensor.n_beams
    a = 2.0 * np.pi * _ROSETTE_HZ[0] * t + offset
    b = 2.0 * np.pi * _ROSETTE_HZ[1] * t + 1.7 * offset
    # |v| <= half: two vectors of half / 2 each; the emitters' spread shrinks the disc by their 1 deg radius.
    spread = np.radians(1.0)
    v = (half - spread) / 2.0 * np.stack([np.cos(a) + np.cos(b), np.sin(a) + np.sin(b)], axis=1)
    v += spread * np.stack([np.cos(offset), np.sin(offset)], axis=1)
    rho, phi = np.linalg.norm(v, axis=1), np.arctan2(v[:, 1], v[:, 0])
    return np.stack([np.cos(rho), np.sin(rho) * np.cos(phi), np.sin(rho) * np.sin(phi)], axis=1)


def _oscillating(sensor: SensorModel, t: np.ndarray) -> np.ndarray:
    """Directions of a 360-deg sensor whose elevation sweeps non-repetitively: azimuth turns once per period,
    elevation = mid + half (0.6 sin + 0.4 sin) of two incommensurate rates, within [elev_min, elev_max]."""
    azim = np.pi - 2.0 * np.pi * (t % sensor.period_s) / sensor.period_s
    mid = np.radians(sensor.elev_max_deg + sensor.elev_min_deg) / 2.0
    half = np.radians(sensor.elev_max_deg - sensor.elev_min_deg) / 2.0
    elev = mid + half * (0.6 * np.sin(2.0 * np.pi * _OSCILLATE_HZ[0] * t)
                         + 0.4 * np.sin(2.0 * np.pi * _OSCILLATE_HZ[1] * t + 1.0))
    return np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], axis=1)


@cache
def _base_directions(sensor: SensorModel) -> np.ndarray:
    elev = np.radians(sensor.elevations_deg)
    azim = np.pi - 2.0 * np.pi * np.arange(sensor.azimuth_steps) / sensor.azimuth_steps  # clockwise from behind
    E, A = np.meshgrid(elev, azim, indexing="ij")
    dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
    dirs.setflags(write=False)
    return dirs


SENSORS: dict[str, SensorModel] = {
    # Velodyne HDL-64E as in KITTI: +2 .. -24.8 deg, ~0.18 deg azimuth at 10 Hz.
    "hdl64": SensorModel("hdl64", 64, 2.0, -24.8, 2000, 0.9, 120.0, 0.02, 0.02),
    # Velodyne VLP-32C: +15 .. -25 deg.
    "vlp32": SensorModel("vlp32", 32, 15.0, -25.0, 1800, 1.0, 120.0, 0.02, 0.02),
    # Velodyne VLP-16: +-15 deg, 2 deg spacing.
    "vlp16": SensorModel("vlp16", 16, 15.0, -15.0, 1800, 1.0, 100.0, 0.02, 0.02),
    # Ouster OS1-64 / OS1-128: uniform beams over +-22.5 deg, 1024 columns at 10 Hz.
    "os1_64": SensorModel("os1_64", 64, 22.5, -22.5, 1024, 0.5, 120.0, 0.02, 0.02),
    "os1_128": SensorModel("os1_128", 128, 22.5, -22.5, 1024, 0.5, 120.0, 0.02, 0.02),
    # Ouster OS0-128: uniform beams over +-45 deg, short range.
    "os0_128": SensorModel("os0_128", 128, 45.0, -45.0, 1024, 0.3, 50.0, 0.02, 0.02),
    # Livox Avia-like: 6 emitters, non-repetitive rosette, ~70 deg circular field of view, 24k points per 0.1 s.
    "avia": SensorModel("avia", 6, 35.0, -35.0, 1, 1.0, 190.0, 0.02, 0.02, pattern="rosette",
                        points_per_frame=24_000, fov_deg=70.4),
    # Livox Mid-360-like: 360 deg x (-7 .. +52 deg), non-repetitive elevation, 20k points per 0.1 s.
    "mid360": SensorModel("mid360", 1, 52.0, -7.0, 1, 0.1, 70.0, 0.02, 0.02, pattern="oscillating",
                          points_per_frame=20_000),
}
"""Sensor presets by name."""


def get_sensor(sensor: str | SensorModel) -> SensorModel:
    """A preset by name, or the model itself."""
    if isinstance(sensor, SensorModel):
        return sensor
    try:
        return SENSORS[sensor]
    except KeyError:
        raise ValueError(f"unknown sensor {sensor!r}; choose from {sorted(SENSORS)}") from None
