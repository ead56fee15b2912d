"""``make_odometry``: the ``odometry.strategy`` key -> the tracker (one place for the CLI, the node, the benchmark)."""

from __future__ import annotations

from ..config import Config
from .odometry import Odometry, PreparedRegistrar
from .tracked import TrackedOdometry


def make_odometry(registrar: PreparedRegistrar, config: Config,
                  bridge_sparse: bool = True) -> Odometry | TrackedOdometry:
    """``tracked``: local-map tracking with the registrar as global stage; ``every_frame``: the registrar on
    every consecutive pair."""
    if config.odometry.strategy == "tracked":
        return TrackedOdometry(registrar, config, bridge_sparse)
    return Odometry(registrar, config, bridge_sparse)
