"""Odometry state machine with a scripted registrar: composition, prior validation, bridging, lost, rejects."""

import numpy as np

from hd2reg_ros.config import Config
from hd2reg_ros.geometry.se3 import make_transform
from hd2reg_ros.odometry import BRIDGED, INIT, LOST, OK, REJECTED, Odometry, run_sequence
from hd2reg_ros.registration.result import RegistrationResult


def step_x(dx: float) -> np.ndarray:
    return make_transform(np.eye(3), [dx, 0.0, 0.0])


class ScriptedRegistrar:
    """Returns queued results in order; records what it was asked."""

    def __init__(self, results):
        self.results = list(results)
        self.calls = []

    def prepare(self, xyz):
        return len(self.calls), xyz.shape[0]

    def register_prepared(self, source, target, initial_guess=None):
        self.calls.append((source, target, initial_guess))
        return self.results.pop(0)


def ok(T):
    return RegistrationResult(T_target_source=T, success=True)


CLOUD = np.random.default_rng(0).uniform(-20, 20, size=(1000, 3))


def test_poses_compose_frame_to_frame():
    reg = ScriptedRegistrar([ok(step_x(1.0)), ok(step_x(1.5))])
    odom = Odometry(reg, Config())
    steps = [odom.add(t, CLOUD) for t in (0, 100, 200)]
    assert [s.status for s in steps] == [INIT, OK, OK]
    np.testing.assert_allclose(steps[2].T_world_frame[:3, 3], [2.5, 0, 0])
    np.testing.assert_allclose(steps[2].T_prev_curr[:3, 3], [1.5, 0, 0])
    # The second registration is seeded with the constant-velocity prior (1 m).
    np.testing.assert_allclose(reg.calls[1][2][:3, 3], [1.0, 0, 0])


def test_failure_is_bridged_then_lost_and_recovers():
    config = Config().with_overrides({"odometry.max_bridged_frames": 2})
    fail = RegistrationResult.failure("no support")
    reg = ScriptedRegistrar([ok(step_x(1.0)), fail, fail, fail, ok(step_x(1.0))])
    odom = Odometry(reg, config)
    steps = [odom.add(t, CLOUD) for t in range(0, 600, 100)]
    assert [s.status for s in steps] == [INIT, OK, BRIDGED, BRIDGED, LOST, OK]
    # Bridged frames follow the prior: 1 m per frame.
    np.testing.assert_allclose([s.T_world_frame[0, 3] for s in steps[:5]], [0, 1, 2, 3, 4])
    assert steps[2].reason == "no support"
    # After LOST the odometry re-anchored on frame 4, so frame 5 registers against it.
    np.testing.assert_allclose(steps[5].T_world_frame[0, 3], 5.0)


def test_implausible_motion_and_prior_deviation_are_rejected():
    reg = ScriptedRegistrar([ok(step_x(1.0)), ok(step_x(40.0)), ok(step_x(9.0))])
    odom = Odometry(reg, Config())
    steps = [odom.add(t, CLOUD) for t in (0, 100, 200, 300)]
    assert steps[2].status == BRIDGED and "implausible translation" in steps[2].reason
    # Frame 3 registers against the anchor (frame 1) over 2 frames: 9 m vs a 2 m prediction (tolerance 2 m per frame) -> rejected.
    assert steps[3].status == BRIDGED and "prediction" in steps[3].reason


def test_bad_input_is_rejected_not_raised():
    reg = ScriptedRegistrar([ok(step_x(1.0))])
    odom = Odometry(reg, Config())
    assert odom.add(0, CLOUD[:10]).status == REJECTED  # too few to start
    assert odom.add(10, np.zeros((5, 2))).status == REJECTED  # wrong shape
    assert odom.add(20, CLOUD).status == INIT
    back = odom.add(5, CLOUD)
    assert back.status == REJECTED and "not after" in back.reason
    nan_cloud = CLOUD.copy()
    nan_cloud[:, 0] = np.nan
    assert odom.add(30, nan_cloud).status == BRIDGED  # no finite points: predicted, not registered
    assert odom.add(40, CLOUD).status == OK


def test_run_sequence_keeps_every_frame_accounted_for():
    reg = ScriptedRegistrar([ok(step_x(1.0))] * 3)
    odom = Odometry(reg, Config())
    frames = [(0, CLOUD), (100, CLOUD[:3]), (200, CLOUD), (300, CLOUD), (400, CLOUD)]
    run = run_sequence(odom, frames, progress=False)
    assert len(run.poses) == len(frames) and not run.rejected
    assert run.status_counts() == {"init": 1, "bridged": 1, "ok": 3}
    assert list(run.kept) == [0, 1, 2, 3, 4]
