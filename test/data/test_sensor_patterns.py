"""Scan patterns beyond spinning 64-beam sensors: their geometry (field of view, density) and per-point time."""

import numpy as np
import pytest

from hd2reg_ros.data.synthetic.sensor import SENSORS, SensorModel
from hd2reg_ros.data.synthetic.world import SyntheticWorld


def angles_deg(dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Elevation and angle from +x of unit directions."""
    return np.degrees(np.arcsin(np.clip(dirs[:, 2], -1, 1))), np.degrees(np.arccos(np.clip(dirs[:, 0], -1, 1)))


@pytest.mark.parametrize("name, beams, half", [("os1_64", 64, 22.5), ("os1_128", 128, 22.5), ("os0_128", 128, 45.0)])
def test_ouster_beams_are_uniform_over_their_field_of_view(name, beams, half):
    sensor = SENSORS[name]
    dirs, t = sensor.rays(np.random.default_rng(0))
    elev, _ = angles_deg(dirs)
    rings = np.unique(np.round(elev, 6))
    assert len(rings) == beams and len(dirs) == beams * sensor.azimuth_steps
    np.testing.assert_allclose(rings[[0, -1]], [-half, half], atol=1e-6)
    np.testing.assert_allclose(np.diff(rings), 2 * half / (beams - 1), atol=1e-6)  # uniform spacing
    # one revolution per period; a column's firing time is its azimuth step, the same for every ring
    assert t.min() == 0.0 and t.max() < sensor.period_s
    np.testing.assert_array_equal(t[:sensor.azimuth_steps], t[sensor.azimuth_steps:2 * sensor.azimuth_steps])


def test_avia_rosette_stays_in_its_circular_field_of_view_and_never_repeats():
    avia = SENSORS["avia"]
    rng = np.random.default_rng(1)
    dirs, t = avia.rays(rng)
    assert len(dirs) == 24_000
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    _, off_axis = angles_deg(dirs)
    assert off_axis.max() <= avia.fov_deg / 2 + 1e-9 and off_axis.max() > 0.9 * avia.fov_deg / 2
    assert np.all(np.diff(t) > 0) and t[0] == 0.0 and t[-1] < avia.period_s

    def covered(d: np.ndarray) -> float:
        """Fraction of 0.5-deg cells of the field of view (in the deflection plane) that a ray falls in."""
        rho = np.arccos(np.clip(d[:, 0], -1, 1))
        phi = np.arctan2(d[:, 2], d[:, 1])
        u = np.degrees(rho * np.cos(phi)) // 0.5
        v = np.degrees(rho * np.sin(phi)) // 0.5
        cells = {(a, b) for a, b in zip(u, v)}
        total = np.pi * (avia.fov_deg / 2 / 0.5) ** 2
        return len(cells) / total

    one = covered(dirs)
    ten = covered(np.vstack([avia.rays(rng)[0] for _ in range(10)]))
    assert 0.3 < one < 0.7  # a 0.1 s rosette leaves gaps between its petals (0.50 at 0.5 deg) ...
    assert ten > 0.95  # ... that later frames fill: the pattern does not repeat (1.0 after 10 frames)
    assert not np.allclose(dirs[:100], avia.rays(rng)[0][:100])


def test_mid360_covers_every_azimuth_within_its_elevation_band():
    mid = SENSORS["mid360"]
    dirs, t = mid.rays(np.random.default_rng(2))
    elev, _ = angles_deg(dirs)
    assert elev.min() >= mid.elev_min_deg - 1e-9 and elev.max() <= mid.elev_max_deg + 1e-9
    assert elev.min() < mid.elev_min_deg + 3 and elev.max() > mid.elev_max_deg - 3
    azim = np.degrees(np.arctan2(dirs[:, 1], dirs[:, 0]))
    assert len(np.unique(np.floor(azim / 5))) == 72  # every 5-deg sector
    # the elevation sweep differs between two revolutions (non-repetitive)
    assert np.abs(elev - angles_deg(mid.rays(np.random.default_rng(3))[0])[0]).max() > 5


def test_scan_timed_gives_each_point_its_firing_time():
    world = SyntheticWorld(5, style="urban", sensor="avia", length_m=120.0)
    pose = world.trajectory(3, np.random.default_rng(0))[0][1]
    xyz, intensity, t = world.sensor.scan_timed(world.scene, pose, np.random.default_rng(4))
    assert len(xyz) == len(intensity) == len(t) > 5000  # most of the 24k rays hit something ahead
    assert np.all((t >= 0) & (t < 0.1))
    again, _ = world.sensor.scan(world.scene, pose, np.random.default_rng(4))
    np.testing.assert_array_equal(xyz, again)  # scan is scan_timed without the times
    _, off_axis = angles_deg(xyz / np.linalg.norm(xyz, axis=1, keepdims=True))
    assert off_axis.max() < 35.2 + 0.5  # range noise moves points along their rays only


def test_pattern_parameters_are_validated():
    with pytest.raises(ValueError, match="pattern"):
        SensorModel("x", 1, 0, 0, 1, 0, 1, 0, 0, pattern="zigzag")
    with pytest.raises(ValueError, match="points_per_frame"):
        SensorModel("x", 1, 0, 0, 1, 0, 1, 0, 0, pattern="rosette", fov_deg=30)
    with pytest.raises(ValueError, match="fov_deg"):
        SensorModel("x", 1, 0, 0, 1, 0, 1, 0, 0, pattern="rosette", points_per_frame=10)
