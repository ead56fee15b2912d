"""Spinning multi-beam LiDAR models that ray-cast a :class:`~.scene.Scene`.

Sensor frame: x forward, y left, z up, origin at the optical centre. A scan is instantaneous (no motion
distortion during the sweep), so the pose of a scan is exact ground truth for every point in it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
import open3d as o3d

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

    def scan(self, scene: Scene, T_world_lidar: np.ndarray,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Ray-cast one revolution from pose ``T_world_lidar`` (4, 4).

        Returns:
            xyz (N, 3) float64 in the sensor frame, intensity (N,) float32 in [0, 1]
            (triangle reflectance x |cos incidence| + noise).
        """
        T = np.asarray(T_world_lidar, dtype=np.float64)
        phase = rng.uniform(0.0, 2.0 * np.pi / self.azimuth_steps) if self.azimuth_jitter else 0.0
        dirs = self.ray_directions(-phase)
        dirs_world = dirs @ T[:3, :3].T
        rays = np.empty((len(dirs), 6), dtype=np.float32)
        rays[:, :3] = T[:3, 3]
        rays[:, 3:] = dirs_world
        hits = scene.raycasting.cast_rays(o3d.core.Tensor(rays))
        t_hit = hits["t_hit"].numpy()
        idx = np.flatnonzero(t_hit <= self.max_range + 5.0 * self.range_noise_sigma)  # inf (no hit) fails too
        r = t_hit[idx].astype(np.float64) + rng.normal(0.0, self.range_noise_sigma, size=len(idx))
        keep = (r >= self.min_range) & (r <= self.max_range) & (rng.random(len(idx)) >= self.dropout)
        idx, r = idx[keep], r[keep]

        normals = hits["primitive_normals"].numpy()[idx].astype(np.float64)
        cos_incidence = np.abs(np.einsum("ij,ij->i", dirs_world[idx], normals))
        reflectance = scene.reflectance_at(hits["geometry_ids"].numpy()[idx], hits["primitive_ids"].numpy()[idx])
        intensity = reflectance * cos_incidence + rng.normal(0.0, self.intensity_noise_sigma, size=len(idx))
        return dirs[idx] * r[:, None], np.clip(intensity, 0.0, 1.0).astype(np.float32)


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
