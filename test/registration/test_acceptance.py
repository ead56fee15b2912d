"""Calibrated acceptance (registration/acceptance.py): every test's reason, the evidence of both backends, and the
rejection of wrong results that the backends' own checks let through (out-of-domain and low-overlap pairs)."""

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hd2reg_ros.config import Config, ModelConfig
from hd2reg_ros.geometry.se3 import (invert, random_transform, rre_deg, rte_m, transform_from_pose,
                                     transform_points)
from hd2reg_ros.geometry.subsample import grid_subsample
from hd2reg_ros.model.packaged import PACKAGED_MODELS
from hd2reg_ros.registration.acceptance import TESTS, Evidence, accept, alignment_evidence, visibility
from hd2reg_ros.registration.fpfh import FpfhRegistrar
from hd2reg_ros.registration.hd2reg_registrar import HD2RegRegistrar
from scene_helpers import structured_scene
from test_hd2reg_matching import oracle_outputs

EVIDENCE_KEYS = set(Evidence.__dataclass_fields__)


def off(**limits) -> Config:
    """Every acceptance threshold 0 (off) except ``limits`` (``{"hd2reg_min_overlap": 0.25}``)."""
    config = Config()
    zero = {f"acceptance.{k}": 0 for k in type(config.acceptance).model_fields if k != "enabled"}
    return config.with_overrides({**zero, **{f"acceptance.{k}": v for k, v in limits.items()}})


def good_evidence(backend="hd2reg") -> Evidence:
    return Evidence(backend=backend, source_points=5000, overlap=0.8, overlap_rmse=0.2, structure_points=2000,
                    structure_overlap=0.85, normal_agreement=0.9, visible_structure_points=1800,
                    visible_structure_overlap=0.9, free_space_violation=0.02, coarse_inliers=150, coarse_inlier_ratio=0.08,
                    fine_inliers=3000, fine_inlier_ratio=0.99, coarse_final_deg=0.3, coarse_final_m=0.1,
                    inlier_overlap_score=0.7, inlier_saliency=0.5)


# --- the decision rule -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("field, kind, label", TESTS)
def test_each_threshold_names_itself_in_the_reason(field, kind, label):
    key = f"hd2reg_{kind}_{field}"
    assert key in type(Config().acceptance).model_fields
    good = getattr(good_evidence(), field)
    limit = good * 2 if kind == "min" else good / 2
    limit = min(limit, 1.0) if kind == "min" and isinstance(good, float) and good <= 1 else limit
    if kind == "min" and isinstance(good, int):
        limit = int(limit)
    config = off(**{key: limit})
    reason = accept(good_evidence(), config)
    sign = "<" if kind == "min" else ">"
    assert reason.startswith(f"acceptance: {label} ") and f" {sign} " in reason, reason
    assert accept(good_evidence(), off()) == ""  # the same evidence passes with the test off


def test_reason_reads_like_the_issue():
    evidence = good_evidence()
    evidence.overlap = 0.08
    assert accept(evidence, off(hd2reg_min_overlap=0.25)) == "acceptance: overlap 0.08 < 0.25"


def test_missing_evidence_a_disabled_section_and_the_backend_prefix():
    evidence = good_evidence("fpfh")
    evidence.inlier_overlap_score = float("nan")  # FPFH has no overlap scores: the test does not apply
    assert accept(evidence, off(hd2reg_min_inlier_overlap_score=0.9)) == ""
    evidence.overlap = 0.01
    assert accept(evidence, off(hd2reg_min_overlap=0.25)) == ""  # another backend's threshold
    assert accept(evidence, off(fpfh_min_overlap=0.25)).startswith("acceptance: overlap")
    disabled = off(fpfh_min_overlap=0.25).with_overrides({"acceptance.enabled": False})
    assert accept(evidence, disabled) == ""


def test_calls_with_a_prior_have_their_own_free_space_threshold():
    evidence = good_evidence()
    evidence.free_space_violation = 0.05  # between the no-prior threshold and the with-prior one
    config = Config().with_overrides({"acceptance.hd2reg_max_free_space_violation": 0.03,
                                      "acceptance.with_prior_max_free_space_violation": 0.07})
    assert accept(evidence, config).startswith("acceptance: free-space violation 0.05 > 0.03")
    assert accept(evidence, config, with_prior=True) == ""
    tighter = config.with_overrides({"acceptance.with_prior_max_free_space_violation": 0.04})
    assert accept(evidence, tighter, with_prior=True) == "acceptance: free-space violation 0.05 > 0.04"
    fpfh_evidence = good_evidence("fpfh")
    fpfh_evidence.free_space_violation = 0.05
    assert accept(fpfh_evidence, config.with_overrides({"acceptance.fpfh_max_free_space_violation": 0.03}),
                  with_prior=True) == ""


@pytest.mark.parametrize("backend", ["hd2reg", "fpfh"])
def test_both_backends_tell_acceptance_whether_the_call_had_a_prior(scene_pair, monkeypatch, backend):
    import hd2reg_ros.registration.fpfh as fpfh_module
    import hd2reg_ros.registration.hd2reg_registrar as hd2reg_module

    module = hd2reg_module if backend == "hd2reg" else fpfh_module
    seen = []
    monkeypatch.setattr(module, "accept", lambda e, c, backend=None, with_prior=False: seen.append(with_prior) or "")
    src, tgt, T_gt, _ = scene_pair
    if backend == "hd2reg":
        fs, ft = oracle_outputs(src, tgt, T_gt, np.random.default_rng(0), outlier_fraction=0.5)
        for guess in (None, T_gt):
            assert matcher().register_features(src, tgt, fs, ft, initial_guess=guess).success
    else:
        for guess in (None, T_gt):
            assert fpfh().register(src, tgt, initial_guess=guess).success
    assert seen and seen[0] is False and seen[-1] is True


def test_evidence_round_trips_through_its_dict():
    e = good_evidence()
    e.inlier_saliency = float("nan")
    back = Evidence.from_dict(e.as_dict())
    assert math.isnan(back.inlier_saliency) and back.coarse_inliers == e.coarse_inliers
    assert Evidence.from_dict({**e.as_dict(), "inlier_saliency": None}).inlier_saliency != 0.0


def test_the_shipped_thresholds_accept_good_evidence_of_both_backends():
    for backend in ("hd2reg", "fpfh"):
        assert accept(good_evidence(backend), Config()) == "", backend


# --- the backends ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def scene_pair():
    """A structured scene seen from two frames (T_gt) and an unrelated scene, as voxelised clouds."""
    rng = np.random.default_rng(21)
    tgt = grid_subsample(structured_scene(11), 0.3)
    T_gt = random_transform(rng, max_angle_deg=20.0, max_translation=3.0, yaw_only=True)
    keep = rng.random(len(tgt)) > 0.2
    src = transform_points(invert(T_gt), tgt[keep]) + rng.normal(scale=0.01, size=(int(keep.sum()), 3))
    other = grid_subsample(structured_scene(29), 0.3)
    return src, tgt, T_gt, other


def fpfh() -> FpfhRegistrar:
    """The FPFH backend with a lower RANSAC cap (a pair without a solution runs to the cap: keeps the test fast)."""
    return FpfhRegistrar(Config().with_overrides({"fpfh.ransac_max_iterations": 2_000}))


def matcher(**hd2reg) -> HD2RegRegistrar:
    config = Config().with_overrides({f"hd2reg.{k}": v for k, v in hd2reg.items()})
    return HD2RegRegistrar(config, model_config=ModelConfig.lidar())


def test_evidence_of_both_backends_is_in_the_result_and_its_summary(scene_pair):
    src, tgt, T_gt, _ = scene_pair
    fs, ft = oracle_outputs(src, tgt, T_gt, np.random.default_rng(0), outlier_fraction=0.5)
    hd = matcher().register_features(src, tgt, fs, ft)
    fp = fpfh().register(src, tgt)
    for result, backend in ((hd, "hd2reg"), (fp, "fpfh")):
        assert result.success, (backend, result.reason)
        assert set(result.evidence) == EVIDENCE_KEYS and result.evidence["backend"] == backend
        assert result.summary()["evidence"] == result.evidence
        assert result.evidence["overlap"] > 0.5 and result.evidence["coarse_inliers"] > 0
        assert rre_deg(result.T_target_source, T_gt) < 1.0 and rte_m(result.T_target_source, T_gt) < 0.2
    assert math.isfinite(hd.evidence["inlier_overlap_score"]) and math.isnan(fp.evidence["inlier_overlap_score"])


def test_a_planted_wrong_pose_with_full_descriptor_support_is_rejected(scene_pair):
    """Descriptors that encode a 15 deg / 5 m wrong pose: RANSAC and the local stage fully agree with it, so only
    the alignment's geometry can tell; it is rejected as an acceptance failure, not reported as success."""
    src, tgt, T_gt, _ = scene_pair
    T_bad = transform_from_pose([5.0, 0.0, 0.0], [0.0, 0.0, np.sin(np.deg2rad(7.5)), np.cos(np.deg2rad(7.5))]) @ T_gt
    fs, ft = oracle_outputs(src, tgt, T_bad, np.random.default_rng(1), outlier_fraction=0.0, radius=0.5)
    result = matcher(keypoints=4000).register_features(src, tgt, fs, ft)
    assert not result.success and result.reason.startswith("acceptance: "), result.reason
    assert result.evidence["coarse_inlier_ratio"] > 0.1  # the descriptors fully support the wrong pose
    np.testing.assert_array_equal(result.T_target_source, np.eye(4))


def test_unrelated_scenes_are_rejected_by_fpfh(scene_pair):
    """The synthetic stand-in of an out-of-domain pair (always runs): two different structured scenes."""
    src, _, _, other = scene_pair
    result = fpfh().register(src, other)
    assert not result.success, result.evidence
    assert result.reason


def test_unrelated_scenes_are_rejected_by_hd2reg_with_oracle_like_support(scene_pair):
    """Descriptors that match unrelated scenes one to one (what an out-of-domain model can do): the pose they
    give has support in the descriptors only, not in the geometry."""
    src, _, T_gt, other = scene_pair
    rng = np.random.default_rng(2)
    half = np.deg2rad(25.0) / 2  # a level pose: the two grounds coincide, as two street scans' would
    T_any = transform_from_pose([3.0, -2.0, 0.0], [0.0, 0.0, np.sin(half), np.cos(half)]) @ T_gt
    # Pretend the scenes correspond under T_any: every source point with an "other" point within 0.5 m (the
    # shared ground, some walls) gets that point's descriptor.
    fs, ft = oracle_outputs(src, other, T_any, rng, outlier_fraction=0.0, radius=0.5)
    # Keypoints = 1000 such source points and their partners (overlap score 1 there, 0 elsewhere), so RANSAC
    # finds T_any with full support and the result reaches the acceptance tests.
    d, j = cKDTree(other).query(transform_points(T_any, src))
    chosen = rng.choice(np.flatnonzero(d < 0.5), 1000, replace=False)
    fs["overlap"], ft["overlap"] = np.zeros(len(src)), np.zeros(len(other))
    fs["overlap"][chosen], ft["overlap"][j[chosen]] = 1.0, 1.0
    result = matcher(keypoints=1000).register_features(src, other, fs, ft)
    assert result.counts["coarse_inliers"] >= 100, result.reason
    assert not result.success, result.evidence
    # The degeneracy check may speak first (only the grounds overlap); the acceptance tests reject it as well.
    assert accept(Evidence.from_dict(result.evidence), Config()).startswith("acceptance: ")


def test_out_of_domain_3dmatch_pair_is_rejected_by_both_backends(real_data):
    """The indoor 3DMatch fragments (outside the LiDAR model's domain): issue 12 saw success with a 161 deg
    error. Either backend may still fail its own checks first; it must never report success."""
    from hd2reg_ros.data.cloud_io import read_points
    from hd2reg_ros.registration.preprocess import clean_cloud

    d = real_data / "3dmatch_redkitchen_0_4"
    if not (d / "cloud_bin_0.ply").exists():
        pytest.skip("3DMatch fixture absent")
    config = Config()
    src = clean_cloud(read_points(d / "cloud_bin_4.ply")[0], config.preprocess).xyz
    tgt = clean_cloud(read_points(d / "cloud_bin_0.ply")[0], config.preprocess).xyz
    registrars = [HD2RegRegistrar(config.with_overrides({"hd2reg.checkpoint": name})) for name in PACKAGED_MODELS]
    for registrar in (*registrars, FpfhRegistrar(config)):
        result = registrar.register(src, tgt)
        assert not result.success, (registrar.name, result.evidence)
        assert result.reason


# --- visibility: what the target's sensor could have seen --------------------------------------------------------

def _wall_scan(x: float, half_width: float = 10.0, step: float = 0.3) -> np.ndarray:
    """A wall x metres ahead of the sensor, as a voxelised scan sees it."""
    y, z = np.meshgrid(np.arange(-half_width, half_width, step), np.arange(-1.5, 3.0, step))
    return np.column_stack([np.full(y.size, x), y.ravel(), z.ravel()])


def test_visibility_splits_seen_hidden_and_seen_through():
    target = _wall_scan(10.0)
    on_wall = target[::7] + [0.05, 0.0, 0.0]
    behind = on_wall * 1.5                   # along the same rays, hidden by the wall: not visible
    in_front = on_wall * 0.5                 # where the target saw empty space: a violation
    aside = on_wall * [-1.0, 1.0, 1.0]       # behind the sensor: the target has no return there
    visible, through = visibility(target, np.vstack([on_wall, behind, in_front, aside]), gate=0.6)
    k = len(on_wall)
    assert visible[:k].all() and not through[:k].any()
    assert not visible[k:2 * k].any()
    assert visible[2 * k:3 * k].all() and through[2 * k:3 * k].all()
    assert not visible[3 * k:].any()


def test_a_right_pose_of_a_partly_shared_view_has_a_high_visible_structure_overlap():
    # Source sees the target's wall plus a second wall off to the side that the target never saw (outside its
    # returns): the plain structure overlap halves, the visible one stays whole. Shift the source 3 m towards the
    # wall (a wrong pose): the wall lands in the space the target saw through.
    from scipy.spatial import cKDTree

    target = _wall_scan(10.0)
    side = _wall_scan(10.0) @ np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # at y = -10, facing
    side = side[side[:, 0] > 1.0]
    source = np.vstack([target, side])
    normals = np.vstack([np.tile([1.0, 0.0, 0.0], (len(target), 1)), np.tile([0.0, 1.0, 0.0], (len(side), 1))])
    tree = cKDTree(target)
    right = alignment_evidence(tree, source, 0.6, np.tile([1.0, 0.0, 0.0], (len(target), 1)), normals, np.eye(3))
    assert right.structure_overlap < 0.75 and right.visible_structure_overlap > 0.95
    assert right.free_space_violation < 0.02
    wrong = alignment_evidence(tree, source - [3.0, 0.0, 0.0], 0.6, np.tile([1.0, 0.0, 0.0], (len(target), 1)),
                               normals, np.eye(3))
    assert wrong.visible_structure_overlap < 0.1 and wrong.free_space_violation > 0.5


def test_a_point_between_the_targets_rays_is_not_seen_through():
    """Target rays 2 deg apart hit a wall at 30 m (each return spread over the 1-deg bins around its own); a source
    point at 20 m 1 deg from the nearest ray, outside that ray's 0.3 m footprint (a thin pole the pattern missed),
    is visible but not a violation; the same point on a ray is one."""
    az = np.radians(np.arange(-20.0, 20.0, 2.0) + 0.5)  # bin centres, 2 deg apart
    el = np.radians(np.arange(-5.0, 5.0, 2.0) + 0.5)
    A, E = np.meshgrid(az, el)
    rays = np.column_stack([np.cos(E.ravel()) * np.cos(A.ravel()), np.cos(E.ravel()) * np.sin(A.ravel()),
                            np.sin(E.ravel())])
    target = 30.0 * rays
    between = 20.0 * np.array([np.cos(az[10] + np.radians(1.0)) * np.cos(el[2]),
                               np.sin(az[10] + np.radians(1.0)) * np.cos(el[2]), np.sin(el[2])])
    on_ray = 20.0 * rays[2 * len(az) + 10]
    visible, through = visibility(target, np.vstack([between, on_ray]), gate=0.6)
    assert visible.all()
    assert not through[0] and through[1]


# --- moving objects: violations that form an object-sized cluster are set aside ---------------------------------

def _box_surface(centre, size, step: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """The four vertical sides of a box (a car's body as a voxelised scan sees it): points and normals."""
    cx, cy, cz = centre
    lx, ly, lz = size
    pts, nrm = [], []
    for sign in (-1.0, 1.0):
        y, z = np.meshgrid(np.arange(-ly / 2, ly / 2, step), np.arange(-lz / 2, lz / 2, step))
        pts.append(np.column_stack([np.full(y.size, cx + sign * lx / 2), cy + y.ravel(), cz + z.ravel()]))
        nrm.append(np.tile([sign, 0.0, 0.0], (y.size, 1)))
        x, z = np.meshgrid(np.arange(-lx / 2, lx / 2, step), np.arange(-lz / 2, lz / 2, step))
        pts.append(np.column_stack([cx + x.ravel(), np.full(x.size, cy + sign * ly / 2), cz + z.ravel()]))
        nrm.append(np.tile([0.0, sign, 0.0], (x.size, 1)))
    return np.vstack(pts), np.vstack(nrm)


@pytest.mark.parametrize("size, lift, set_aside", [((4.5, 1.8, 1.5), 0.0, True),    # a car that drove off
                                                   ((0.6, 0.6, 1.8), 0.0, True),    # a pedestrian
                                                   ((12.0, 0.3, 3.0), 0.0, False),  # a wall where the target saw through
                                                   ((0.6, 0.6, 6.0), 0.0, False),   # a pole seen through below 2 m
                                                   ((4.5, 1.8, 1.5), 1.5, False)])  # car-sized, 1.7 m up
def test_a_moving_car_in_the_overlap_does_not_fail_the_free_space_test(size, lift, set_aside):
    # The target saw a wall 12 m ahead and nothing in front of it; the source, at the right pose, also saw an
    # object 6 m ahead, standing on the road, that had gone when the target scanned. A car-sized cluster is set
    # aside as an object that moved; a wall or a pole in that space is not, nor the same box 1.7 m off the
    # road: that is how a wrong pose looks.
    target = _wall_scan(12.0)
    obj, obj_normals = _box_surface((6.0, 0.5, lift), size)
    gx, gy = np.meshgrid(np.arange(2.0, 12.0, 0.5), np.arange(-6.0, 6.0, 0.5))  # the road the object stands on
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, -size[2] / 2 - 0.2)])
    source = np.vstack([target, obj, ground])
    normals = np.vstack([np.tile([1.0, 0.0, 0.0], (len(target), 1)), obj_normals,
                         np.tile([0.0, 0.0, 1.0], (len(ground), 1))])
    tree = cKDTree(target)
    wall_normals = np.tile([1.0, 0.0, 0.0], (len(target), 1))
    cfg = Config()
    before = alignment_evidence(tree, source, 0.6, wall_normals, normals, np.eye(3))  # no object size: all count
    assert before.free_space_violation > cfg.acceptance.hd2reg_max_free_space_violation
    from hd2reg_ros.registration.acceptance import ObjectSize

    geo = alignment_evidence(tree, source, 0.6, wall_normals, normals, np.eye(3), objects=ObjectSize.of(cfg))
    assert geo.free_space_violation_all == pytest.approx(before.free_space_violation)
    if set_aside:
        assert geo.free_space_violation == 0.0 and geo.object_clusters == 1
    else:
        assert geo.free_space_violation == pytest.approx(before.free_space_violation) and geo.object_clusters == 0
    evidence = good_evidence()
    evidence.free_space_violation = geo.free_space_violation
    assert (accept(evidence, cfg) == "") == set_aside


@pytest.mark.parametrize("target", [2, 4, 102])
def test_real_ouster_pairs_with_traffic_are_accepted(real_data, target):
    # Consecutive MulRan Riverside02 keyframes (a real Ouster OS1-64 on a road with traffic), right poses that the
    # free-space test refused while it counted the vehicles that had moved between the scans (0.08-0.15 of the visible
    # structure); their violations form vehicle-sized clusters and are set aside.
    from hd2reg_ros.data.keyframe_set import KeyframeSet

    d = real_data / "mulran_riverside02_keyframes_0-139"
    if not (d / "Scans").is_dir():
        pytest.skip("MulRan keyframes absent")
    ks = KeyframeSet.open(d)
    registrar = HD2RegRegistrar(Config())
    result = registrar.register(ks.scan(target + 1), ks.scan(target))
    assert result.success, result.reason
    assert result.evidence["free_space_violation_all"] > 0.03 and result.evidence["object_clusters"] >= 1
    assert rte_m(result.T_target_source, ks.T_target_source(target, target + 1)) < 0.2


def test_a_moving_car_in_a_synthetic_pair_leaves_the_right_pose_accepted():
    # Two HDL-64 scans 1 s apart in a world with traffic (the lead car, oncoming cars, pedestrians): the right pose
    # puts the source's moving actors where the target saw through (11 % of the visible structure). HD2Reg
    # registers it; judged with every violation counted, the same evidence is refused.
    from hd2reg_ros.data.synthetic.world import dynamic_pair

    pair = dynamic_pair(seed=0, sensor="hdl64", style="urban", frames_apart=10)
    assert pair.source_labels.sum() > 100  # moving points in the source
    cfg = Config()
    result = HD2RegRegistrar(cfg).register(pair.source, pair.target)
    assert result.success, result.reason
    assert rte_m(result.T_target_source, pair.T_target_source) < 0.1
    assert rre_deg(result.T_target_source, pair.T_target_source) < 0.3
    evidence = Evidence.from_dict(result.evidence)
    assert evidence.object_clusters >= 1 and evidence.free_space_violation < 0.03
    evidence.free_space_violation = evidence.free_space_violation_all
    assert accept(evidence, cfg).startswith("acceptance: free-space violation")
