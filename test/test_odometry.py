"""The tracker with scripted registrars: a motion model in time (stamps, not frame counts), the one gate (rotation
and translation against the prediction), bridging by seconds, the cross-check of large corrections, rejects."""

import numpy as np
import pytest

from hd2reg_ros.config import Config
from hd2reg_ros.geometry.se3 import invert, make_transform, rre_deg, rte_m
from hd2reg_ros.odometry import BRIDGED, INIT, LOST, OK, REJECTED, Odometry, run_sequence
from hd2reg_ros.odometry.motion_model import se3_exp, se3_log
from hd2reg_ros.registration.result import RegistrationResult
from scipy.spatial.transform import Rotation

SEC = 1_000_000_000


def step_x(dx: float) -> np.ndarray:
    return make_transform(np.eye(3), [dx, 0.0, 0.0])


def yaw(deg: float) -> np.ndarray:
    return make_transform(Rotation.from_euler("z", deg, degrees=True).as_matrix(), [0.0, 0.0, 0.0])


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


def drive(times_s, speed=lambda t: 10.0 + 0 * t, yaw_rate_dps=lambda t: 3.0 + 0 * t):
    """Planar poses T_world_lidar at ``times_s`` of a vehicle with the given speed and yaw rate (1 ms Euler)."""
    t_end = float(max(times_s))
    ts = np.arange(0.0, t_end + 1e-3, 1e-3)
    heading = np.concatenate([[0.0], np.cumsum(np.radians(yaw_rate_dps(ts[:-1])) * 1e-3)])
    v = speed(ts)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(np.stack([v[:-1] * np.cos(heading[:-1]),
                                                            v[:-1] * np.sin(heading[:-1])], 1) * 1e-3, 0)])
    poses = []
    for t in times_s:
        i = int(round(t * 1e3))
        poses.append(make_transform(Rotation.from_euler("z", heading[i]).as_matrix(), [*xy[i], 0.0]))
    return np.array(poses)


class GroundTruthRegistrar:
    """Answers every pair from the ground truth; ``plant`` maps (source, target) frame indices -> an error applied
    to the answer (T_true @ error) or a failure reason. Frames are identified by a marker point the test adds."""

    def __init__(self, poses, plant=None, default=None):
        self.poses, self.plant, self.default = poses, dict(plant or {}), default
        self.calls = []

    def prepare(self, xyz):
        return int(round((xyz[0, 0] - 2.0) * 10.0))

    def register_prepared(self, source, target, initial_guess=None):
        self.calls.append((source, target))
        T = invert(self.poses[target]) @ self.poses[source]
        planted = self.plant.get((source, target))
        if planted is None and self.default is not None:
            planted = self.default(source, target, T)
        if isinstance(planted, str):
            return RegistrationResult.failure(planted)
        return ok(T if planted is None else T @ planted)


def cloud(k):
    """CLOUD with frame index k as the first point (the GroundTruthRegistrar's marker)."""
    return np.vstack([[2.0 + 0.1 * k, 0.0, 0.0], CLOUD])


def run(odom, stamps_s, indices=None):
    indices = range(len(stamps_s)) if indices is None else indices
    return [odom.add(int(round(stamps_s[i] * SEC)), cloud(i)) for i in indices]


def step_error(steps, poses, stamps_s, k):
    """(m, deg) error of the measured motion of an ok step: anchor frame -> this frame vs the ground truth."""
    by_stamp = {s.stamp_ns: (i, s) for i, s in enumerate(steps)}
    i, s = by_stamp[steps[k].stamp_ns]
    a = [j for j, st in enumerate(stamps_s) if int(round(st * SEC)) == s.anchor_stamp_ns][0]
    b = [j for j, st in enumerate(stamps_s) if int(round(st * SEC)) == s.stamp_ns][0]
    anchor_step = next(x for x in steps if x.stamp_ns == s.anchor_stamp_ns)
    est = invert(anchor_step.T_world_frame) @ s.T_world_frame
    gt = invert(poses[a]) @ poses[b]
    return rte_m(est, gt), rre_deg(est, gt)


def test_poses_compose_frame_to_frame():
    reg = ScriptedRegistrar([ok(step_x(1.0)), ok(step_x(1.05))])
    odom = Odometry(reg, Config())
    steps = [odom.add(t, CLOUD) for t in (0, SEC // 10, 2 * SEC // 10)]
    assert [s.status for s in steps] == [INIT, OK, OK]
    np.testing.assert_allclose(steps[2].T_world_frame[:3, 3], [2.05, 0, 0])
    np.testing.assert_allclose(steps[2].T_prev_curr[:3, 3], [1.05, 0, 0])
    # The second registration is seeded with the motion model's prediction: 10 m/s for 0.1 s.
    np.testing.assert_allclose(reg.calls[1][2][:3, 3], [1.0, 0, 0])


def test_the_prediction_is_a_velocity_in_time():
    # 10 m/s measured over 0.1 s predicts 5 m over the next 0.5 s: the interval comes from the stamps.
    reg = ScriptedRegistrar([ok(step_x(1.0)), ok(step_x(5.0))])
    odom = Odometry(reg, Config())
    steps = [odom.add(t, CLOUD) for t in (0, SEC // 10, 6 * SEC // 10)]
    assert [s.status for s in steps] == [INIT, OK, OK]
    np.testing.assert_allclose(reg.calls[1][2][:3, 3], [5.0, 0, 0])
    # On an arc the constant-twist prediction follows the arc (SE(3) exponential), not the scaled chord.
    xi = np.array([10.0, 0, 0, 0, 0, np.radians(10.0)])
    np.testing.assert_allclose(odom.motion.predict(2.0, xi), se3_exp(xi * 2.0))
    np.testing.assert_allclose(se3_log(se3_exp(xi * 2.0)), xi * 2.0, atol=1e-12)


def test_dropped_frames_in_live_mode_are_accepted_when_correct():
    # A node answering a 10 Hz sensor at ~1 Hz: 7 m/s, a correct 7 m registration over each 1 s (the issue's
    # "implausible translation 6.20 m over 1 frame(s)") is accepted, and so are irregular intervals.
    stamps = [0.0, 1.0, 2.0, 3.1, 3.9, 5.2, 6.0]
    poses = drive(stamps, speed=lambda t: 7.0 + 0.5 * np.sin(0.5 * t), yaw_rate_dps=lambda t: 4.0 * np.cos(0.3 * t))
    steps = run(Odometry(GroundTruthRegistrar(poses), Config()), stamps)
    assert [s.status for s in steps] == [INIT] + [OK] * 6, [s.reason for s in steps]
    assert all(s.reason == "" for s in steps)
    # The same 7 m in 0.1 s is 70 m/s: beyond max_speed_mps, implausible.
    odom = Odometry(ScriptedRegistrar([ok(step_x(7.0))]), Config())
    odom.add(0, CLOUD)
    s = odom.add(SEC // 10, CLOUD)
    assert s.status == BRIDGED and "implausible translation" in s.reason


def test_planted_wrong_result_is_rejected_at_step_5():
    # Every 5th frame of a 10 Hz drive (0.5 s): a result 15 deg / 5 m off (the 4.9 m / 16 deg) at frame 3
    # is never published as ok, the next frame refutes it and the trajectory stays on the ground truth.
    stamps = [0.5 * k for k in range(8)]
    poses = drive(stamps)
    wrong = make_transform(Rotation.from_euler("z", 15, degrees=True).as_matrix(), [5.0, 0.0, 0.0])
    reg = GroundTruthRegistrar(poses, plant={(3, 2): wrong})
    steps = run(Odometry(reg, Config()), stamps)
    assert steps[3].status == BRIDGED and "large correction" in steps[3].reason
    assert [s.status for s in steps] == [INIT, OK, OK, BRIDGED, OK, OK, OK, OK]
    assert "not confirmed" in steps[4].reason and steps[4].anchor_stamp_ns == steps[2].stamp_ns
    for k in (4, 5, 6, 7):
        assert rte_m(steps[k].T_world_frame, invert(poses[0]) @ poses[k]) < 1e-6
    # The same planted error only in translation (5 m) or only in rotation (15 deg) is rejected too.
    for err in (step_x(5.0), yaw(15.0)):
        steps = run(Odometry(GroundTruthRegistrar(poses, plant={(3, 2): err}), Config()), stamps)
        assert steps[3].status == BRIDGED and steps[4].status == OK


def test_wrong_rotation_with_right_translation_is_rejected():
    stamps = [0.1 * k for k in range(6)]
    poses = drive(stamps)
    reg = GroundTruthRegistrar(poses, plant={(3, 2): yaw(4.0)})  # translation exact, rotation 4 deg off
    steps = run(Odometry(reg, Config()), stamps)
    assert steps[3].status == BRIDGED and "deg away from the motion model's prediction" in steps[3].reason
    dev_m = float(steps[3].reason.split("large correction, ")[1].split(" m /")[0])
    assert dev_m < 1e-6  # the translation agreed: the rotation alone rejected it
    assert [s.status for s in steps] == [INIT, OK, OK, BRIDGED, OK, OK]


def test_bridging_ends_after_max_bridge_sec_not_after_a_frame_count():
    config = Config().with_overrides({"odometry.max_bridge_sec": 0.5})
    fail = RegistrationResult.failure("no support")
    for rate_hz, n_bridged in ((20.0, 10), (5.0, 2)):
        period = 1.0 / rate_hz
        reg = ScriptedRegistrar([ok(step_x(10.0 * period))] + [fail] * 12 + [ok(step_x(10.0 * period))])
        odom = Odometry(reg, config)
        steps = [odom.add(int(round(k * period * SEC)), CLOUD) for k in range(15)]
        statuses = [s.status for s in steps]
        # Failures begin at frame 2 (one period after the anchor, frame 1): bridged while <= 0.5 s after it.
        assert statuses[2:2 + n_bridged] == [BRIDGED] * n_bridged, (rate_hz, statuses)
        assert statuses[2 + n_bridged] == LOST, (rate_hz, statuses)
        assert "beyond max_bridge_sec" in steps[2 + n_bridged].reason
        # Bridged frames follow the prediction: 10 m/s.
        np.testing.assert_allclose(steps[2 + n_bridged - 1].T_world_frame[0, 3], 10.0 * period * (1 + n_bridged))
        # The lost frame re-anchored (re-localised at its predicted pose): the next frame registers onto it.
        assert reg.calls[2 + n_bridged][1] == reg.calls[1 + n_bridged][0]


def test_failure_is_bridged_then_lost_and_recovers():
    config = Config().with_overrides({"odometry.max_bridge_sec": 0.25})
    fail = RegistrationResult.failure("no support")
    reg = ScriptedRegistrar([ok(step_x(1.0)), fail, fail, fail, ok(step_x(1.0))])
    odom = Odometry(reg, config)
    steps = [odom.add(t, CLOUD) for t in range(0, 6 * SEC // 10, SEC // 10)]
    assert [s.status for s in steps] == [INIT, OK, BRIDGED, BRIDGED, LOST, OK]
    np.testing.assert_allclose([s.T_world_frame[0, 3] for s in steps[:5]], [0, 1, 2, 3, 4])
    assert steps[2].reason == "no support"
    # After LOST the odometry re-anchored on frame 4, so frame 5 registers against it (1 m in 0.1 s: the kept
    # twist predicts it).
    assert reg.calls[-1][1] == reg.calls[-2][0]
    np.testing.assert_allclose(steps[5].T_world_frame[0, 3], 5.0)


def test_a_large_correction_after_a_gap_is_confirmed_by_the_next_frame():
    # 10 m/s, then a 2 s hole during which the vehicle accelerates to 16 m/s: the first frame after the hole is
    # ~6 m from the constant-velocity prediction (beyond the 4 m cap) although correct. It is published with the
    # prediction (lost: past the 1 s horizon, but no re-anchor), and the next frame confirms it: registered onto
    # the anchor and onto the candidate, the triangle closes, and that frame is ok on the true trajectory.
    stamps = [0.0, 0.1, 0.2, 0.3, 2.3, 2.4, 2.5]
    poses = drive(stamps, speed=lambda t: np.clip(10.0 + 3.0 * (t - 0.3), 10.0, 16.0))
    reg = GroundTruthRegistrar(poses)
    steps = run(Odometry(reg, Config()), stamps)
    assert [s.status for s in steps] == [INIT, OK, OK, OK, LOST, OK, OK], [s.reason for s in steps]
    assert "large correction" in steps[4].reason and "awaiting" in steps[4].reason
    assert "confirmed the large correction" in steps[5].reason
    assert reg.calls[3:6] == [(4, 3), (5, 3), (5, 4)]  # the candidate, then the next frame onto anchor, candidate
    for k in (5, 6):
        assert rte_m(steps[k].T_world_frame, invert(poses[0]) @ poses[k]) < 1e-6
    # The candidate frame itself carried the prediction, not the unconfirmed result.
    assert rte_m(steps[4].T_world_frame, invert(poses[0]) @ poses[4]) > 4.0


def test_a_wrong_large_correction_is_refuted_by_the_next_frame():
    stamps = [0.0, 0.1, 0.2, 0.3, 2.3, 2.4, 2.5]
    poses = drive(stamps, speed=lambda t: np.clip(10.0 + 3.0 * (t - 0.3), 10.0, 16.0))
    reg = GroundTruthRegistrar(poses, plant={(4, 3): step_x(-3.0)})  # wrong, yet nearer the prediction
    steps = run(Odometry(reg, Config()), stamps)
    assert steps[4].status == LOST and "awaiting" in steps[4].reason
    # The next frame does not close the triangle; its own registration onto the anchor is itself a large
    # correction (the true one), so it becomes the candidate and the frame after confirms it.
    assert steps[5].status == LOST and "not confirmed" in steps[5].reason
    assert steps[6].status == OK and "confirmed" in steps[6].reason
    assert rte_m(steps[6].T_world_frame, invert(poses[0]) @ poses[6]) < 1e-6
    assert all(s.status != OK for s in steps[4:6])


@pytest.mark.parametrize("seed", range(7, 17))
def test_random_drops_and_a_hole_give_no_accepted_bad_step(seed):
    # A smooth drive at 10 Hz, 40 % of the frames dropped at random and a 2 s hole; the registrar is wrong
    # (1-20 deg, 1-8 m) on 15 % of the pairs, fails on 5 % and beyond 40 m. Every ok step is right (the
    # planted errors are >= 1 m; the target's bad step is > 0.5 m or > 2 deg). 40 seeds were checked, 10 run.
    rng = np.random.default_rng(seed)
    stamps = [0.1 * k for k in range(300)]
    poses = drive(stamps, speed=lambda t: 10.0 + 4.0 * np.sin(0.2 * t), yaw_rate_dps=lambda t: 6.0 * np.sin(0.15 * t))
    keep = [k for k in range(300) if (rng.random() > 0.4 or k == 0) and not 100 <= k < 120]

    def bad(source, target, T):
        r = np.random.default_rng([seed, source, target]).random(3)
        if target == 0:  # the first motion has no prediction to be judged against (absolute limits only)
            return None
        if np.linalg.norm(T[:3, 3]) > 40.0 or r[0] < 0.05:
            return "no support"
        if r[0] < 0.20:
            return make_transform(Rotation.from_rotvec(np.radians(1 + 19 * r[1]) * np.array([0, 0.3, 1]) /
                                                       np.linalg.norm([0, 0.3, 1])).as_matrix(),
                                  [1 + 7 * r[2], 2 * r[1], 0.0])
        return None

    steps = run(Odometry(GroundTruthRegistrar(poses, default=bad), Config()), stamps, keep)
    statuses = [s.status for s in steps]
    assert statuses.count(OK) > 0.6 * len(steps)
    worst = [step_error(steps, poses, stamps, k) for k, s in enumerate(steps) if s.status == OK]
    assert max(e[0] for e in worst) < 1e-3 and max(e[1] for e in worst) < 1e-3
    assert {BRIDGED, LOST} <= set(statuses)  # the paths were exercised: bridging and the hole


def test_bad_input_is_rejected_not_raised():
    reg = ScriptedRegistrar([ok(step_x(1.0))])
    odom = Odometry(reg, Config())
    assert odom.add(0, CLOUD[:10]).status == REJECTED  # too few to start
    assert odom.add(SEC // 10, np.zeros((5, 2))).status == REJECTED  # wrong shape
    assert odom.add(2 * SEC // 10, CLOUD).status == INIT
    back = odom.add(SEC // 20, CLOUD)
    assert back.status == REJECTED and "not after" in back.reason
    nan_cloud = CLOUD.copy()
    nan_cloud[:, 0] = np.nan
    assert odom.add(3 * SEC // 10, nan_cloud).status == BRIDGED  # no finite points: predicted, not registered
    assert odom.add(4 * SEC // 10, CLOUD).status == OK


def test_the_node_mode_rejects_sparse_frames_without_touching_the_state():
    odom = Odometry(ScriptedRegistrar([ok(step_x(1.0))]), Config(), bridge_sparse=False)
    assert odom.add(0, CLOUD).status == INIT
    assert odom.add(SEC // 10, CLOUD[:50]).status == REJECTED
    assert odom._index == 0 and odom._bridged == 0 and not odom.motion.known
    assert odom.add(2 * SEC // 10, CLOUD).status == OK


def test_run_sequence_keeps_every_frame_accounted_for():
    reg = ScriptedRegistrar([ok(step_x(2.0)), ok(step_x(1.0)), ok(step_x(1.0))])
    odom = Odometry(reg, Config())
    frames = [(k * SEC // 10, CLOUD if k != 1 else CLOUD[:3]) for k in range(5)]
    run_ = run_sequence(odom, frames, progress=False)
    assert len(run_.poses) == len(frames) and not run_.rejected
    assert run_.status_counts() == {"init": 1, "bridged": 1, "ok": 3}
    assert list(run_.kept) == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("key", ["max_speed_mps", "max_angular_rate_dps", "max_accel_mps2", "max_bridge_sec"])
def test_time_based_keys_are_validated(key):
    with pytest.raises(ValueError):
        Config().with_overrides({f"odometry.{key}": -1.0})
