"""The registrar on a CUDA device (``hd2reg.device: cuda``): pyramids built there, the CPU's result within
round-off. The CUDA tests skip without a device (scripts/gpu_check.sh runs them where there is one)."""

import numpy as np
import pytest

from hd2reg_ros.config import Config
from hd2reg_ros.data.cloud_io import read_points
from hd2reg_ros.eval.registration_metrics import pair_errors
from hd2reg_ros.registration.hd2reg_registrar import HD2RegRegistrar
from hd2reg_ros.registration.preprocess import clean_cloud


def kitti_pair(real_data):
    folder = real_data / "kitti00_frames0-1"
    config = Config()
    return [clean_cloud(read_points(folder / f"00000{i}.bin")[0], config.preprocess).xyz for i in (1, 0)]


def test_a_cpu_model_builds_its_pyramids_on_the_host():
    reg = HD2RegRegistrar(Config())
    assert reg.device.type == "cpu" and reg.pyramid_device is None


@pytest.mark.cuda
def test_registrar_on_cuda_gives_the_cpu_result(real_data):
    src, tgt = kitti_pair(real_data)
    cpu = HD2RegRegistrar(Config())
    gpu = HD2RegRegistrar(Config().with_overrides({"hd2reg.device": "cuda"}))
    assert gpu.device.type == "cuda" and gpu.pyramid_device.type == "cuda"
    frame = gpu.prepare(src)
    assert all(t.device.type == "cuda" for t in frame.pyramid.points + frame.pyramid.neighbors)
    expected, got = cpu.register(src, tgt), gpu.register(src, tgt)
    assert expected.success and got.success, (expected.reason, got.reason)
    rre, rte = pair_errors(got.T_target_source, expected.T_target_source)
    assert rre < 0.05 and rte < 0.02, (rre, rte)
    assert np.isfinite(got.timings_ms["encoder"]) and got.timings_ms["encoder"] > 0
