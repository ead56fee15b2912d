"""Odometry: the trackers (``odometry.py``: the registrar on every consecutive pair; ``tracked.py``: local-map
tracking with the registrar as global stage; ``factory.py`` picks one from ``odometry.strategy``), the motion
model in time (``motion_model.py``), the local map (``local_map.py``) and the one plausibility gate every
published pose passes (``gate.py``). The trackers never import the network (model/)."""

from .factory import make_odometry
from .motion_model import MotionModel
from .odometry import (BRIDGED, INIT, LOST, OK, REJECTED, Odometry, OdometryStep, PreparedRegistrar, SequenceRun,
                       run_sequence)
from .tracked import PREDICT, REGISTER, TRACK, TrackedOdometry

__all__ = ["BRIDGED", "INIT", "LOST", "OK", "PREDICT", "REGISTER", "REJECTED", "TRACK", "MotionModel", "Odometry",
           "OdometryStep", "PreparedRegistrar", "SequenceRun", "TrackedOdometry", "make_odometry", "run_sequence"]
