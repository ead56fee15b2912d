"""numpy's BLAS runs on one thread once the hd2reg backend has registered; torch's pool is left to its key."""

import threading

import numpy as np
import torch
from threadpoolctl import ThreadpoolController, threadpool_info

from hd2reg_ros.config import Config, ModelConfig
from hd2reg_ros.model.hd2reg import HD2RegNet
from hd2reg_ros.registration.hd2reg_registrar import HD2RegRegistrar
from hd2reg_ros.registration.threadpools import limit_blas_threads


def _blas_threads() -> list[int]:
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def _set_blas(n: int) -> None:
    ThreadpoolController().select(user_api="blas").limit(limits=n)


def test_a_registration_runs_with_one_blas_thread_and_leaves_torch_alone(monkeypatch):
    import hd2reg_ros.registration.hd2reg_registrar as module

    seen = []
    real = module.descriptor_matches

    def spy(*args, **kwargs):
        seen.append(_blas_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(module, "descriptor_matches", spy)
    torch_before = torch.get_num_threads()
    _set_blas(2)
    try:
        mc = ModelConfig.lidar(neighbor_limits=[20, 20, 20, 20])
        registrar = HD2RegRegistrar(Config(), model=HD2RegNet(mc).eval(), model_config=mc)
        cloud = np.random.default_rng(0).uniform(-20, 20, (3000, 3))
        registrar.register(cloud, cloud + 0.1)
        assert seen and all(set(s) == {1} for s in seen)
        assert torch.get_num_threads() == torch_before
    finally:
        _set_blas(2)


def test_a_registrar_limits_blas_when_built_and_the_limit_holds_in_other_threads():
    """The node builds its registrar and registers in a worker thread: the limit set at construction holds there."""
    _set_blas(2)
    seen = {}
    try:
        mc = ModelConfig.lidar(neighbor_limits=[20, 20, 20, 20])
        HD2RegRegistrar(Config(), model=HD2RegNet(mc).eval(), model_config=mc)
        worker = threading.Thread(target=lambda: seen.setdefault("worker", _blas_threads()))
        worker.start()
        worker.join(10)
        assert set(seen["worker"]) == {1} and set(_blas_threads()) == {1}
        limit_blas_threads()  # idempotent
        assert set(_blas_threads()) == {1}
    finally:
        _set_blas(2)
