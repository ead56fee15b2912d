"""Odometry: the tracker (``odometry.py``), the motion model in time (``motion_model.py``) and the one
plausibility gate every published pose passes (``gate.py``). The tracker never imports the network (model/)."""

from .motion_model import MotionModel
from .odometry import (BRIDGED, INIT, LOST, OK, REJECTED, Odometry, OdometryStep, PreparedRegistrar, SequenceRun,
                       run_sequence)

__all__ = ["BRIDGED", "INIT", "LOST", "OK", "REJECTED", "MotionModel", "Odometry", "OdometryStep",
           "PreparedRegistrar", "SequenceRun", "run_sequence"]
