"""The tracked strategy on a synthetic drive through a structured scene: local-map tracking, the registrar as
global stage after a stamp gap and a degenerate frame, keyframe checks (counted; a correction applied only where
the evidence prefers it, and told by the step), and the strategy key choosing the tracker."""

import numpy as np
import pytest

from hd2reg_ros.config import Config
from hd2reg_ros.geometry.se3 import invert, rre_deg, rte_m
from hd2reg_ros.odometry import INIT, OK, REGISTER, TRACK, Odometry, TrackedOdometry, make_odometry
from hd2reg_ros.odometry.local_map import LocalMap
from hd2reg_ros.registration.preprocess import clean_cloud
from hd2reg_ros.registration.result import RegistrationResult
from scene_helpers import structured_scene
from test_odometry import SEC, drive

FRAMES = 30  # 3 s at 10 Hz, 5 m/s: 15 m of travel


@pytest.fixture(scope="module")
def world():
    """(scene points, poses T_world_lidar of the drive, stamps)."""
    times = np.arange(FRAMES) * 0.1
    poses = drive(times, speed=lambda t: 5.0 + 0 * t, yaw_rate_dps=lambda t: 4.0 + 0 * t)
    poses[:, :3, 3] += [-8.0, -3.0, 1.8]
    return structured_scene(3), poses, (times * SEC).astype(np.int64)


def scan(world, i: int, seed: int = 0) -> np.ndarray:
    """The scene seen from pose i: every point in the sensor frame, a different random 60 % each frame."""
    points, poses, _ = world
    keep = np.random.default_rng(1000 * seed + i).random(len(points)) < 0.6
    P = poses[i]
    return (points[keep] - P[:3, 3]) @ P[:3, :3]


class GroundTruthRegistrar:
    """Knows which frame a cleaned cloud is (by its sum) and answers with the true relative pose; ``plant``
    adds an error to every registration except the first motion's."""

    def __init__(self, world, config, plant=None):
        self.poses = world[1]
        self.plant = plant
        self.ids = {}
        for i in range(FRAMES):
            self.ids[self._key(clean_cloud(scan(world, i), config.preprocess).xyz)] = i
        self.calls = []

    @staticmethod
    def _key(xyz):
        return tuple(np.round(xyz.sum(axis=0), 3))

    def prepare(self, xyz):
        return self.ids.get(self._key(xyz), -1)

    def register_prepared(self, source, target, initial_guess=None):
        self.calls.append((source, target))
        if source < 0 or target < 0:
            return RegistrationResult.failure("unknown frame")
        T = invert(self.poses[target]) @ self.poses[source]
        if self.plant is not None and (source, target) != (1, 0):
            T = T @ self.plant
        return RegistrationResult(T, success=True)


def config(**overrides):
    return Config().with_overrides({"odometry.keyframe_check": "sync", **overrides})


def run(odom, world, frames=range(FRAMES), replace=None):
    steps = {}
    for i in frames:
        xyz = replace[i] if replace and i in replace else scan(world, i)
        steps[i] = odom.add(int(world[2][i]), xyz)
    odom.close()
    return steps


def error(world, steps, i):
    poses = world[1]
    gt = invert(poses[0]) @ poses[i]
    return rte_m(steps[i].T_world_frame, gt), rre_deg(steps[i].T_world_frame, gt)


def test_the_strategy_key_picks_the_tracker(world):
    reg = GroundTruthRegistrar(world, Config())
    assert isinstance(make_odometry(reg, Config()), TrackedOdometry)  # the default
    assert isinstance(make_odometry(reg, Config().with_overrides({"odometry.strategy": "every_frame"})), Odometry)


def test_local_map_tracks_a_synthetic_drive(world):
    cfg = config()
    reg = GroundTruthRegistrar(world, cfg)
    odom = TrackedOdometry(reg, cfg)
    steps = run(odom, world)
    assert steps[0].status == INIT
    # The first motion has no velocity to predict from: scan-to-scan GICP measures it and the registrar checks it
    # at once; every later frame is tracked on the map.
    assert "first motion by scan-to-scan GICP" in steps[1].reason and reg.calls == [(1, 0)]
    assert all((steps[i].status, steps[i].path) == (OK, TRACK) for i in range(1, FRAMES))
    assert max(error(world, steps, i)[0] for i in steps) < 0.05
    assert max(error(world, steps, i)[1] for i in steps) < 0.2
    assert odom.counters["tracked"] == FRAMES - 1 and odom.counters["tracking_rejected"] == 0


def test_keyframe_checks_are_counted_and_agree_on_a_good_track(world):
    cfg = config(**{"odometry.keyframe_distance_m": 4.0})
    odom = TrackedOdometry(GroundTruthRegistrar(world, cfg), cfg)
    run(odom, world)
    # The first motion's frame (checked at once), then one every 4 m of the 15 m travelled.
    assert odom.counters["keyframes"] == odom.counters["keyframe_checks"] == 4
    assert odom.counters["keyframe_disagreements"] == 0 and odom.counters["keyframe_check_failures"] == 0


def test_a_planted_wrong_keyframe_correction_is_not_applied(world):
    # The registrar answers every keyframe check 1.3 m off in z (and the first motion's check right): the issue's
    # relief failure, where such results passed acceptance and were applied as the more accurate motion. The
    # evidence (a plausible drift over 4 m, the fit of both poses on the keyframe pair) keeps the tracking.
    cfg = config(**{"odometry.keyframe_distance_m": 4.0})
    planted = np.eye(4)
    planted[:3, 3] = [0.0, 0.0, 1.3]
    odom = TrackedOdometry(GroundTruthRegistrar(world, cfg, plant=planted), cfg)
    steps = run(odom, world)
    assert odom.counters["keyframe_disagreements"] == odom.counters["keyframe_corrections_refused"] == 3
    # Only the first motion's check (right, millimetres from the tracking) may correct anything.
    assert odom.counters["keyframe_corrections"] <= 1 and odom.counters["keyframe_correction_max_m"] < 0.01
    told = [s for s in steps.values() if "tracking kept" in s.reason]
    assert len(told) == 3 and all("registrar off the tracking by 1.30 m" in s.reason for s in told)
    assert all("0.00 m" in s.correction for s in steps.values() if s.correction)
    assert max(error(world, steps, i)[0] for i in steps) < 0.05  # the poses stay the tracking's, right


def test_a_small_right_correction_is_applied_and_told_by_the_step(world):
    # The tracking is pushed 0.25 m sideways once (a scan mis-registered inside the gate's tolerance); the next
    # keyframe check, right, is within a plausible drift: with odometry.keyframe_correction_gain 0.5 half of it
    # is applied, counted with its size, and the step that follows says it was corrected.
    cfg = config(**{"odometry.keyframe_distance_m": 4.0, "odometry.keyframe_correction_gain": 0.5})
    odom = TrackedOdometry(GroundTruthRegistrar(world, cfg), cfg)
    _, poses, stamps = world
    steps = {}
    for i in range(FRAMES):
        steps[i] = odom.add(int(stamps[i]), scan(world, i))
        if i == 5:
            shift = np.eye(4)
            shift[:3, 3] = [0.0, 0.25, 0.0]
            odom._last = (odom._last[0], shift @ odom._last[1])
            odom._last_pose = shift @ odom._last_pose
            odom.map.transform(shift)
    odom.close()
    corrected = [i for i, s in steps.items() if "50% of the way to the registrar's 0.2" in s.correction]
    assert len(corrected) == 1 and corrected[0] > 5 and steps[corrected[0]].status == OK
    assert 0.15 < odom.counters["keyframe_correction_max_m"] < 0.35
    assert error(world, steps, FRAMES - 1)[0] < 0.15  # the 0.25 m shift halved (and less after later checks)


def test_a_short_gap_is_tracked_and_checked_by_the_registrar_at_once(world):
    cfg = config()
    reg = GroundTruthRegistrar(world, cfg)
    odom = TrackedOdometry(reg, cfg)
    frames = [i for i in range(FRAMES) if not 10 <= i < 18]  # 0.9 s without frames: within max_bridge_sec
    steps = run(odom, world, frames)
    assert (steps[18].status, steps[18].path) == (OK, TRACK) and "checked by the registrar" in steps[18].reason
    assert reg.calls == [(1, 0), (18, 1)]  # the first motion's check, then one at once (onto that keyframe)
    assert odom.counters["keyframe_checks"] == 2 and odom.counters["keyframe_disagreements"] == 0
    assert max(error(world, steps, i)[0] for i in steps) < 0.05


def test_a_gap_within_track_max_gap_is_tracked_on_the_map_and_checked(world):
    cfg = config(**{"odometry.track_max_gap_sec": 2.0})
    reg = GroundTruthRegistrar(world, cfg)
    odom = TrackedOdometry(reg, cfg)
    frames = [i for i in range(FRAMES) if not 5 <= i < 22]  # 1.7 s: within track_max_gap_sec
    steps = run(odom, world, frames)
    assert (steps[22].status, steps[22].path) == (OK, TRACK) and "checked by the registrar" in steps[22].reason
    assert (22, 1) in reg.calls and odom.counters["keyframe_disagreements"] == 0
    assert max(error(world, steps, i)[0] for i in steps) < 0.05


def test_a_gap_beyond_tracking_is_placed_by_the_registrar_after_its_cross_check(world):
    cfg = config()
    reg = GroundTruthRegistrar(world, cfg)
    odom = TrackedOdometry(reg, cfg)
    frames = [i for i in range(FRAMES) if not 5 <= i < 22]  # 1.7 s without frames: beyond max_bridge_sec
    steps = run(odom, world, frames)
    # The registrar places frame 22 onto frame 4 (the last accepted), but 1.7 s is too late for the prediction
    # to vouch for it: a large correction, confirmed by frame 23 (onto 4 and onto 22).
    assert steps[22].status == "lost" and "awaiting the next frame's cross-check" in steps[22].reason
    assert (22, 4) in reg.calls and (23, 4) in reg.calls and (23, 22) in reg.calls
    assert (steps[23].status, steps[23].path) == (OK, REGISTER) and "confirmed" in steps[23].reason
    assert all(steps[i].path == TRACK for i in frames if i > 23)
    assert max(error(world, steps, i)[0] for i in steps if i != 22) < 0.05


def test_a_degenerate_frame_is_rejected_by_tracking_and_placed_by_the_registrar(world):
    cfg = config()
    reg = GroundTruthRegistrar(world, cfg)
    flat = scan(world, 15)
    flat = flat[flat[:, 2] < -1.7]  # the ground only (the sensor is 1.8 m above it): one plane
    # The registrar needs to know this frame too.
    reg.ids[reg._key(clean_cloud(flat, cfg.preprocess).xyz)] = 15
    odom = TrackedOdometry(reg, cfg)
    steps = run(odom, world, replace={15: flat})
    assert (steps[15].status, steps[15].path) == (OK, REGISTER)
    assert "tracking rejected: tracking: degenerate geometry" in steps[15].reason
    assert odom.counters["tracking_rejected"] == 1
    assert all(steps[i].path == TRACK for i in range(16, FRAMES))
    assert max(error(world, steps, i)[0] for i in steps) < 0.05


def test_the_async_check_lands_and_close_finishes_it(world):
    cfg = Config().with_overrides({"odometry.keyframe_check": "async", "odometry.keyframe_distance_m": 4.0})
    odom = TrackedOdometry(GroundTruthRegistrar(world, cfg), cfg)
    run(odom, world)  # run() closes: the worker has finished
    assert odom.counters["keyframe_checks"] >= 2 and odom.counters["keyframe_disagreements"] == 0
    assert odom._pool is None


def test_a_sparse_frame_is_bridged_or_rejected_never_tracked(world):
    cfg = config()
    sparse = {12: scan(world, 12)[:50]}
    steps = run(TrackedOdometry(GroundTruthRegistrar(world, cfg), cfg), world, replace=sparse)
    assert (steps[12].status, steps[12].path) == ("bridged", "predict") and "too few points" in steps[12].reason
    assert all(steps[i].status == OK for i in range(13, FRAMES))
    strict = run(TrackedOdometry(GroundTruthRegistrar(world, cfg), cfg, bridge_sparse=False), world, replace=sparse)
    assert strict[12].status == "rejected" and strict[12].T_world_frame is None


def test_a_rotation_a_hair_off_orthogonal_does_not_abort_the_process(world):
    # KISS-ICP's Sophus aborts (SIGABRT, no exception) on a rotation 1e-11 off orthogonal, which chained
    # predictions reach: the local map re-orthonormalises whatever it passes on.
    lm = LocalMap(Config())
    frame, source = lm.downsample(scan(world, 0))
    skewed = np.eye(4)
    skewed[0, 1] = skewed[1, 2] = 3e-9
    lm.update(frame, skewed)
    T, why = lm.register(source, skewed)
    lm.update(frame, T, predicted=skewed)
    assert why == "" and np.allclose(T, np.eye(4), atol=1e-3)


def test_a_jump_is_caught_and_the_poses_are_right_again(world):
    # From stamp 15 on, the scans are those 5 frames (2.5 m) ahead: a mis-stamped or kidnapped sensor. Tracking
    # either rejects it (the registrar places it after the next frame's cross-check) or absorbs it inside the
    # gate's tolerance, where the next keyframe check (every 4 m here) fits the pair clearly better and corrects it
    # (test_keyframe_evidence covers that rule on its own). Either way the jump is caught within a keyframe and
    # the poses are right from there.
    cfg = config(**{"odometry.keyframe_distance_m": 4.0})
    reg = GroundTruthRegistrar(world, cfg)
    odom = TrackedOdometry(reg, cfg)
    _, poses, stamps = world
    steps = []
    for k in range(FRAMES - 5):
        i = k if k < 15 else k + 5
        steps.append((i, odom.add(int(stamps[k]), scan(world, i))))
    odom.close()
    caught = next(k for k, (_, s) in enumerate(steps) if k >= 15 and (s.path == REGISTER or s.correction))
    assert caught <= 19
    for i, s in steps[caught:]:
        if s.status == OK:  # a bridged frame carries the prediction, whose velocity the jump spoiled
            assert rte_m(s.T_world_frame, invert(poses[0]) @ poses[i]) < 0.1
    assert steps[-1][1].status == OK


def test_vgicp_refinement_removes_the_point_to_point_bias_on_a_hand_held_livox_walk():
    """Consecutive non-repetitive (Avia-like) scans of a hand-held walk sample the surfaces at different places;
    point-to-point ICP onto the half-voxel map is biased by it, ``odometry.track_refine: vgicp`` is not."""
    from hd2reg_ros.data.synthetic.world import SyntheticWorld
    from hd2reg_ros.odometry.motion_model import se3_exp

    world = SyntheticWorld(991, style="campus", sensor="avia", length_m=SyntheticWorld.length_for_frames(30))
    rng = np.random.default_rng([991, 1])
    poses, _ = world.trajectory(30, rng, motion="handheld")
    scans = [world.scan(P, rng)[0] for P in poses[:12]]
    errors = {}
    for refine in ("none", "vgicp"):
        lm = LocalMap(Config().with_overrides({"odometry.track_refine": refine}))
        lm.update(lm.downsample(scans[0])[0], np.eye(4))
        errs = []
        for k in range(1, len(scans)):
            gt = invert(poses[0]) @ poses[k]
            frame, icp_points = lm.downsample(scans[k])
            T, _ = lm.register(icp_points, gt @ se3_exp(np.array([0.1, 0.1, 0.0, 0.0, 0.0, 0.01])), frame=frame)
            errs.append(rte_m(T, gt))
            lm.update(frame, gt)  # the map from true poses: only the registration is judged
        errors[refine] = np.array(errs)
    assert np.median(errors["vgicp"]) < 0.01 and errors["vgicp"].max() < 0.03
    assert np.median(errors["vgicp"]) < 0.3 * np.median(errors["none"])
