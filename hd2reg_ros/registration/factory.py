"""One factory from the configuration to a registration backend (used by the CLI, the odometry and the node)."""

from __future__ import annotations

from ..config import Config


def make_registrar(config: Config):
    """``registration.backend`` -> a registrar with ``prepare`` / ``register_prepared`` / ``register``."""
    backend = config.registration.backend
    if backend == "fpfh":
        from .fpfh import FpfhRegistrar

        return FpfhRegistrar(config)
    if backend == "hd2reg":
        from .hd2reg_registrar import HD2RegRegistrar

        return HD2RegRegistrar(config)
    raise ValueError(f"unknown registration backend {backend!r}")
