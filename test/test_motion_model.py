"""The motion model's adaptive tolerance floor: a smooth drive keeps the formula's tolerance; motions that keep
departing from the prediction (ramps, body vibration) widen it, to at most ADAPT_MAX times the formula."""

import numpy as np

from hd2reg_ros.config import Config
from hd2reg_ros.geometry.se3 import make_transform
from hd2reg_ros.odometry.motion_model import ADAPT_MAX, MotionModel
from scipy.spatial.transform import Rotation

SEC = 1_000_000_000
C = Config().odometry


def step(pitch_deg: float = 0.0) -> np.ndarray:
    """1 m forward in 0.1 s, pitched by ``pitch_deg``."""
    return make_transform(Rotation.from_euler("y", pitch_deg, degrees=True).as_matrix(), [1.0, 0.0, 0.0])


def drive(pitches) -> MotionModel:
    model = MotionModel()
    t = 0
    for p in pitches:
        model.tolerance(C, t, 0.1)  # what the tracker asks before judging the motion
        model.update(step(p), t, t + SEC // 10)
        t += SEC // 10
    return model


def formula(model: MotionModel, anchor_ns: int) -> float:
    """The tolerance without the adaptive floor, at the same state."""
    saved, model.recent_dev = model.recent_dev, (0.0, 0.0)
    value = model.tolerance(C, anchor_ns, 0.1).dev_deg
    model.recent_dev = saved
    return value


def test_a_smooth_drive_keeps_the_formulas_tolerance():
    smooth = drive([0.0] * 30)
    assert smooth.tolerance(C, 3 * SEC, 0.1).dev_deg == formula(smooth, 3 * SEC)


def test_motions_that_keep_departing_widen_the_tolerance_up_to_its_ceiling():
    shaky = drive([0.3 * (-1) ** k for k in range(30)])  # a pitch swinging by 0.6 deg from frame to frame
    assert formula(shaky, 3 * SEC) < shaky.tolerance(C, 3 * SEC, 0.1).dev_deg <= ADAPT_MAX * formula(shaky, 3 * SEC)
    wild = drive([3.0 * (-1) ** k for k in range(30)])  # far beyond: each sample clipped, the ceiling holds
    assert wild.tolerance(C, 3 * SEC, 0.1).dev_deg <= ADAPT_MAX * formula(wild, 3 * SEC) + 1e-9
