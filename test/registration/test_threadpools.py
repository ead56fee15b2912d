"""numpy's BLAS runs on one thread inside a registration and gets its thread count back after it."""

import numpy as np
import torch
from threadpoolctl import threadpool_info

from hd2reg_ros.config import Config, ModelConfig
from hd2reg_ros.model.hd2reg import HD2RegNet
from hd2reg_ros.registration.hd2reg_registrar import HD2RegRegistrar
from hd2reg_ros.registration.threadpools import single_threaded_blas


def _blas_threads() -> list[int]:
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_the_blas_limit_holds_inside_restores_after_and_leaves_torch_alone():
    before, torch_before = _blas_threads(), torch.get_num_threads()
    assert before, "numpy's BLAS is not visible to threadpoolctl"
    try:
        with single_threaded_blas():
            assert set(_blas_threads()) == {1}
            torch.set_num_threads(1)  # what registration.threads does inside a registration
        assert _blas_threads() == before
        assert torch.get_num_threads() == 1  # the OpenMP pool is not restored over the key's setting
    finally:
        torch.set_num_threads(torch_before)


def test_a_registration_runs_with_one_blas_thread(monkeypatch):
    import hd2reg_ros.registration.hd2reg_registrar as module

    seen = []
    real = module.descriptor_matches

    def spy(*args, **kwargs):
        seen.append(_blas_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(module, "descriptor_matches", spy)
    mc = ModelConfig.lidar(neighbor_limits=[20, 20, 20, 20])
    registrar = HD2RegRegistrar(Config(), model=HD2RegNet(mc).eval(), model_config=mc)
    cloud = np.random.default_rng(0).uniform(-20, 20, (3000, 3))
    before = _blas_threads()
    registrar.register(cloud, cloud + 0.1)
    assert seen and all(set(s) == {1} for s in seen)
    assert _blas_threads() == before
