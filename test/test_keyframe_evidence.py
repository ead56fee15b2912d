"""The keyframe-correction rule on its own: the registrar's keyframe motion corrects the tracking only when the
evidence prefers it (odometry/keyframe_evidence.py)."""

import numpy as np
import pytest

from hd2reg_ros.config import Config
from hd2reg_ros.geometry.se3 import invert, make_transform
from hd2reg_ros.odometry.keyframe_evidence import CorrectionLimits, judge_correction
from scene_helpers import structured_scene

LIMITS = CorrectionLimits.of(Config().odometry)


@pytest.fixture(scope="module")
def keyframes():
    """Two views of one scene 8 m apart (each in its own sensor frame) and the true T_old_new."""
    scene = structured_scene(5)
    T_world_old = make_transform(np.eye(3), [-4.0, 0.0, 1.8])
    T_world_new = make_transform(np.eye(3), [4.0, 0.0, 1.8])
    rng = np.random.default_rng(0)
    old = (scene[rng.random(len(scene)) < 0.5] - T_world_old[:3, 3])
    new = (scene[rng.random(len(scene)) < 0.5] - T_world_new[:3, 3])
    return old, new, invert(T_world_old) @ T_world_new


def offset(T: np.ndarray, xyz) -> np.ndarray:
    return make_transform(np.eye(3), xyz) @ T


def test_a_registrar_result_a_metre_off_in_z_is_refused(keyframes):
    old, new, truth = keyframes
    decision = judge_correction(old, new, offset(truth, [0.0, 0.0, 1.3]), truth, LIMITS)
    assert not decision.apply and "beyond a plausible drift" in decision.why and decision.dev_m == pytest.approx(1.3)


def test_a_tracking_jump_is_corrected_when_the_registrar_fits_clearly_better(keyframes):
    old, new, truth = keyframes
    decision = judge_correction(old, new, truth, offset(truth, [2.3, 0.0, 0.0]), LIMITS)
    assert decision.apply and "clearly better" in decision.why


def test_a_plausible_drift_is_kept_by_default_and_fused_at_a_gain(keyframes):
    # Two estimates of the keyframe motion within a plausible drift of each other: by default the tracking stays;
    # with odometry.keyframe_correction_gain set, the correction is applied that fraction of the way.
    old, new, truth = keyframes
    kept = judge_correction(old, new, truth, offset(truth, [0.0, 0.3, 0.0]), LIMITS)
    assert not kept.apply and "within a plausible drift: tracking kept" in kept.why
    half = CorrectionLimits.of(Config().with_overrides({"odometry.keyframe_correction_gain": 0.5}).odometry)
    decision = judge_correction(old, new, truth, offset(truth, [0.0, 0.3, 0.0]), half)
    assert decision.apply and decision.gain == 0.5
    assert decision.why == "re-anchored 50% of the way to the registrar's 0.30 m / 0.00 deg"


def test_a_registrar_result_the_tracking_fits_clearly_better_is_not_applied(keyframes):
    # Within a plausible drift of each other, the registrar's 0.3 m off: the tracked pose fits the pair clearly
    # better (RMSE), so nothing is fused.
    old, new, truth = keyframes
    decision = judge_correction(old, new, offset(truth, [0.0, 0.3, 0.0]), truth, LIMITS)
    assert not decision.apply and "the tracking fits the keyframes clearly better" in decision.why
