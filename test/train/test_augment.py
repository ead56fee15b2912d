"""Pair augmentation: yaw-only for LiDAR, full rotation indoors, bounded noise, order kept, deterministic."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hd2reg_ros.geometry.alignment import umeyama
from hd2reg_ros.geometry.se3 import rotation_angle_deg
from hd2reg_ros.train.augment import AugmentConfig, augment_pair


def _clouds(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    return rng.uniform(-20.0, 20.0, size=(500, 3)), rng.uniform(-20.0, 20.0, size=(400, 3))


def _similarity(raw: np.ndarray, out: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(rotation, scale, rms residual) of the best similarity raw -> out."""
    T, c = umeyama(raw, out.astype(np.float64), with_scale=True)
    residual = raw @ T[:3, :3].T + T[:3, 3] - out
    return T[:3, :3] / c, c, float(np.sqrt(np.mean(np.sum(residual ** 2, axis=1))))


def test_lidar_defaults_documented() -> None:
    cfg = AugmentConfig.for_lidar()
    assert cfg.rotation == "z" and cfg.max_angle_deg == 360.0 and cfg.rotate_which == "either"
    assert cfg.noise_sigma == pytest.approx(0.015) and cfg.scale_range == (0.95, 1.05) and cfg.shift_max == 2.0
    assert AugmentConfig.for_lidar(0.6).noise_sigma == pytest.approx(0.03)
    indoor = AugmentConfig.for_indoor()
    assert indoor.rotation == "full" and indoor.noise_sigma == pytest.approx(0.0025)
    assert indoor.scale_range is None and indoor.shift_max == 0.0


def test_lidar_rotation_only_about_z(rng: np.random.Generator) -> None:
    src, tgt = _clouds(rng)
    rigid = dataclasses.replace(AugmentConfig.for_lidar(), noise_sigma=0.0, scale_range=None, shift_max=0.0)
    rotated = {"src": 0, "tgt": 0}
    for seed in range(20):
        s_in, t_in = augment_pair(src, tgt, np.random.default_rng(seed), rigid)
        for name, raw, out in (("src", src, s_in), ("tgt", tgt, t_in)):
            # Yaw about the sensor origin: z and the horizontal range of every point are unchanged.
            np.testing.assert_allclose(out[:, 2], raw[:, 2], atol=1e-5)
            np.testing.assert_allclose(np.linalg.norm(out[:, :2], axis=1), np.linalg.norm(raw[:, :2], axis=1),
                                       atol=1e-4)
            if not np.allclose(out, raw, atol=1e-4):
                rotated[name] += 1
        assert [np.allclose(s_in, src, atol=1e-4), np.allclose(t_in, tgt, atol=1e-4)].count(False) == 1
    assert rotated["src"] > 0 and rotated["tgt"] > 0  # 'either' picks both clouds over the draws

    # With noise, scale and shift on, the map raw -> input is still a similarity whose rotation is a pure yaw.
    full_cfg = AugmentConfig.for_lidar()
    for seed in range(10):
        s_in, t_in = augment_pair(src, tgt, np.random.default_rng(seed), full_cfg)
        for raw, out in ((src, s_in), (tgt, t_in)):
            R, c, rms = _similarity(raw, out)
            assert 0.95 - 1e-6 <= c <= 1.05 + 1e-6
            assert rms < 0.015 * 1.05  # the uniform jitter, |each coordinate| <= 1.5 cm
            assert np.degrees(np.arccos(np.clip(R[2, 2], -1.0, 1.0))) < 0.05  # z axis kept


def test_full_rotation_is_rigid_and_tilts(rng: np.random.Generator) -> None:
    src, tgt = _clouds(rng)
    cfg = dataclasses.replace(AugmentConfig.for_indoor(), noise_sigma=0.0, rotate_which="src")
    tilts = []
    for seed in range(10):
        s_in, t_in = augment_pair(src, tgt, np.random.default_rng(seed), cfg)
        np.testing.assert_allclose(t_in, tgt, atol=1e-5)  # only src rotated
        R, c, rms = _similarity(src, s_in)
        assert abs(c - 1.0) < 1e-6 and rms < 1e-4
        tilts.append(np.degrees(np.arccos(np.clip(R[2, 2], -1.0, 1.0))))
    assert max(tilts) > 30.0  # not yaw-only
    small = dataclasses.replace(cfg, max_angle_deg=10.0)
    for seed in range(10):
        s_in, _ = augment_pair(src, tgt, np.random.default_rng(seed), small)
        assert rotation_angle_deg(_similarity(src, s_in)[0]) <= 10.0 + 1e-3


def test_shapes_order_and_noise_bound(rng: np.random.Generator) -> None:
    src, tgt = _clouds(rng)
    cfg = AugmentConfig(rotation="none", noise_sigma=0.01)
    s_in, t_in = augment_pair(src, tgt, np.random.default_rng(3), cfg)
    assert s_in.shape == src.shape and t_in.shape == tgt.shape
    assert s_in.dtype == np.float32 and t_in.dtype == np.float32
    for raw, out in ((src, s_in), (tgt, t_in)):
        err = np.abs(out.astype(np.float64) - raw)
        assert err.max() <= 0.01 + 1e-5  # row k is still point k, moved by at most the half-width
        assert err.max() > 0.005  # the jitter is there
    none_src, none_tgt = augment_pair(src, tgt, np.random.default_rng(3), None)
    np.testing.assert_array_equal(none_src, src.astype(np.float32))
    np.testing.assert_array_equal(none_tgt, tgt.astype(np.float32))


def test_deterministic_under_rng(rng: np.random.Generator) -> None:
    src, tgt = _clouds(rng)
    cfg = AugmentConfig.for_lidar()
    a = augment_pair(src, tgt, np.random.default_rng(11), cfg)
    b = augment_pair(src, tgt, np.random.default_rng(11), cfg)
    c = augment_pair(src, tgt, np.random.default_rng(12), cfg)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0])


def test_invalid_config_rejected() -> None:
    with pytest.raises(ValueError):
        AugmentConfig(rotation="x")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        AugmentConfig(scale_range=(1.2, 0.8))
    with pytest.raises(ValueError):
        AugmentConfig(noise_sigma=-1.0)
