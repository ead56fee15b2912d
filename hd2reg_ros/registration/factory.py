"""One factory from the configuration to a registration backend (used by the CLI, the odometry and the node)."""

from __future__ import annotations

import zipfile

from ..config import Config
from ..model.packaged import DEFAULT_MODEL, resolve_checkpoint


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


def describe_checkpoint(value: str) -> str:
    """``hd2reg.checkpoint`` as logs and diagnostics show it: '' -> 'lidar (default)', else the value."""
    return value or f"{DEFAULT_MODEL} (default)"


def registrar_config_problem(config: Config, changed: set[str] | frozenset[str] = frozenset()) -> str:
    """What the schema cannot check about the keys in ``changed``, cheaply (no model loading): the checkpoint is
    an existing torch archive and the device exists. '' when fine; else a one-line reason."""
    if "hd2reg.checkpoint" in changed and config.hd2reg.checkpoint:
        path = resolve_checkpoint(config.hd2reg.checkpoint)
        if not path.is_file():
            return f"hd2reg.checkpoint: no file at {path}"
        if not zipfile.is_zipfile(path):
            return f"hd2reg.checkpoint: {path} is not a checkpoint (not a torch zip archive)"
    if "hd2reg.device" in changed and config.registration.backend == "hd2reg":
        from ..model.device import resolve_device

        try:
            resolve_device(config.hd2reg.device)
        except ValueError as e:
            return f"hd2reg.device: {e}"
    return ""
