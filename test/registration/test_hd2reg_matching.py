"""HD2Reg global-to-local matching with oracle descriptors (no trained model needed)."""

import os

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hd2reg_ros.config import Config, ModelConfig
from hd2reg_ros.geometry.se3 import invert, random_transform, rre_deg, rte_m, transform_from_pose, transform_points
from hd2reg_ros.geometry.subsample import grid_subsample
from hd2reg_ros.registration.global_match import ransac_on_correspondences
from hd2reg_ros.registration.hd2reg_registrar import HD2RegRegistrar
from hd2reg_ros.registration.surface import gicp_align
from scene_helpers import structured_scene


def oracle_outputs(src, tgt, T_gt, rng, outlier_fraction, noise=0.05, dim=32, radius=0.2):
    """Descriptors that encode the ground truth: tgt gets random unit vectors, each src point its GT partner's
    vector plus noise; a known fraction of src descriptors (and all without a partner) are random."""
    def unit(x):
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    d, j = cKDTree(tgt).query(transform_points(T_gt, src))
    out_s, out_t = {}, {}
    for key in ("f_low", "f_high"):
        ft = unit(rng.normal(size=(len(tgt), dim)))
        fs = unit(ft[j] + noise * rng.normal(size=(len(src), dim)))
        bad = (rng.random(len(src)) < outlier_fraction) | (d > radius)
        fs[bad] = unit(rng.normal(size=(int(bad.sum()), dim)))
        out_s[key], out_t[key] = fs, ft
    for key in ("s_low", "s_high", "overlap"):
        out_s[key], out_t[key] = np.ones(len(src)), np.ones(len(tgt))
    return out_s, out_t


def matcher(acceptance: dict | None = None, **hd2reg) -> HD2RegRegistrar:
    config = Config().with_overrides({**{f"hd2reg.{k}": v for k, v in hd2reg.items()},
                                      **{f"acceptance.{k}": v for k, v in (acceptance or {}).items()}})
    return HD2RegRegistrar(config, model_config=ModelConfig.lidar())


@pytest.fixture(scope="module")
def pair():
    rng = np.random.default_rng(7)
    tgt = grid_subsample(structured_scene(11), 0.3)
    T_gt = random_transform(rng, max_angle_deg=30.0, max_translation=5.0)
    # Source: the same surface seen from the moved frame, with 1 cm noise and 20 % of the points missing.
    keep = rng.random(len(tgt)) > 0.2
    src = transform_points(invert(T_gt), tgt[keep]) + rng.normal(scale=0.01, size=(int(keep.sum()), 3))
    return src, tgt, T_gt


def test_recovers_transform_with_oracle_descriptors(pair):
    src, tgt, T_gt = pair
    fs, ft = oracle_outputs(src, tgt, T_gt, np.random.default_rng(0), outlier_fraction=0.5)
    result = matcher().register_features(src, tgt, fs, ft)
    assert result.success, result.reason
    assert rre_deg(result.T_target_source, T_gt) < 0.05
    assert rte_m(result.T_target_source, T_gt) < 0.01
    assert result.counts["fine_pairs_used"] >= 100 and not result.counts["fine_fallback"]
    assert {"global", "local"} <= set(result.timings_ms)


def test_gicp_refinement_is_the_last_stage_and_only_when_configured(pair):
    src, tgt, T_gt = pair
    fs, ft = oracle_outputs(src, tgt, T_gt, np.random.default_rng(0), outlier_fraction=0.5)
    plain = matcher(refine="none").register_features(src, tgt, fs, ft)
    refined = matcher(refine="gicp").register_features(src, tgt, fs, ft)
    assert plain.success and refined.success
    assert "refine" not in plain.timings_ms and "refine" in refined.timings_ms
    assert rre_deg(refined.T_target_source, T_gt) < 0.05 and rte_m(refined.T_target_source, T_gt) < 0.01


def test_gicp_refinement_pulls_a_close_start_onto_the_surface(pair):
    src, tgt, T_gt = pair
    rng = np.random.default_rng(8)
    start = random_transform(rng, max_angle_deg=1.0, max_translation=0.2) @ T_gt
    assert rre_deg(start, T_gt) > 0.2 or rte_m(start, T_gt) > 0.05
    m = matcher()
    T = gicp_align(m.surface(src), m.surface(tgt), start, 2.0 * m.model_config.first_voxel)
    assert rre_deg(T, T_gt) < 0.05 and rte_m(T, T_gt) < 0.01


def test_global_stage_within_ransac_tolerance_at_70_percent_outliers(pair):
    src, tgt, T_gt = pair
    rng = np.random.default_rng(1)
    # 1000 keypoint matches: each source keypoint with its true partner, then 70 % of them re-pointed at random.
    ks = np.sort(rng.choice(len(src), 1000, replace=False))
    _, partner = cKDTree(tgt).query(transform_points(T_gt, src[ks]))
    matched = partner.copy()
    outliers = rng.random(len(ks)) < 0.7
    matched[outliers] = rng.integers(0, len(tgt), int(outliers.sum()))
    pairs = np.column_stack([np.arange(len(ks)), matched])
    inlier_rate = np.mean(np.linalg.norm(transform_points(T_gt, src[ks]) - tgt[matched], axis=1) < 0.6)
    assert inlier_rate < 0.32  # the matches really are ~70 % outliers
    coarse = ransac_on_correspondences(src[ks], tgt, pairs, distance=0.6, seed=0)
    # Every source keypoint lands within the RANSAC tolerance of where the ground truth puts it.
    err = np.linalg.norm(transform_points(coarse.T_target_source, src[ks]) - transform_points(T_gt, src[ks]), axis=1)
    assert np.max(err) < 0.6
    assert len(coarse.inliers) >= 0.25 * len(ks)


def test_deterministic_under_seed(pair):
    src, tgt, T_gt = pair
    fs, ft = oracle_outputs(src, tgt, T_gt, np.random.default_rng(2), outlier_fraction=0.5)
    a = matcher().register_features(src, tgt, fs, ft).T_target_source
    b = matcher().register_features(src, tgt, fs, ft).T_target_source
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_single_plane_is_a_failure_with_reason():
    rng = np.random.default_rng(3)
    tgt = grid_subsample(np.column_stack([rng.uniform(-20, 20, 30000), rng.uniform(-20, 20, 30000),
                                          np.zeros(30000)]), 0.3)
    T_gt = random_transform(rng, 10.0, 2.0, yaw_only=True)
    src = transform_points(invert(T_gt), tgt)
    fs, ft = oracle_outputs(src, tgt, T_gt, rng, outlier_fraction=0.3)
    result = matcher().register_features(src, tgt, fs, ft)
    assert not result.success and "degenerate" in result.reason
    np.testing.assert_array_equal(result.T_target_source, np.eye(4))


def test_matches_on_one_plane_of_a_constrained_scene_are_not_degenerate(pair):
    """Degeneracy is judged on the scene overlap: correct matches that all lie on the ground of a scene with walls
    and poles fix the transform (point to point) and must not be reported as degenerate."""
    src, tgt, T_gt = pair
    rng = np.random.default_rng(6)
    fs, ft = oracle_outputs(src, tgt, T_gt, rng, outlier_fraction=0.3)
    off_ground = transform_points(T_gt, src)[:, 2] > 0.2
    for key in ("f_low", "f_high"):
        noise = rng.normal(size=(int(off_ground.sum()), fs[key].shape[1]))
        fs[key][off_ground] = noise / np.linalg.norm(noise, axis=1, keepdims=True)
    result = matcher().register_features(src, tgt, fs, ft)
    assert result.success, result.reason
    assert rre_deg(result.T_target_source, T_gt) < 0.1 and rte_m(result.T_target_source, T_gt) < 0.05
    assert result.counts["overlap_points"] > 0.5 * len(src)


def test_no_support_is_a_failure_with_reason(pair):
    src, tgt, _ = pair
    rng = np.random.default_rng(4)
    unit = lambda x: x / np.linalg.norm(x, axis=1, keepdims=True)  # noqa: E731
    fs = {"f_low": unit(rng.normal(size=(len(src), 32))), "f_high": unit(rng.normal(size=(len(src), 32)))}
    ft = {"f_low": unit(rng.normal(size=(len(tgt), 32))), "f_high": unit(rng.normal(size=(len(tgt), 32)))}
    for d, n in ((fs, len(src)), (ft, len(tgt))):
        d.update(s_low=np.ones(n), s_high=np.ones(n), overlap=np.ones(n))
    result = matcher(min_coarse_inliers=30).register_features(src, tgt, fs, ft)
    assert not result.success and "support" in result.reason


def test_too_few_points_is_a_failure_with_reason():
    reg = matcher()
    pts = np.random.default_rng(5).uniform(-1, 1, size=(30, 3))
    result = reg.register_prepared(reg.prepare(pts), reg.prepare(pts))
    assert not result.success and "too few" in result.reason


def test_prepared_frames_carry_their_encoding_and_match_the_pair_path(pair):
    """Odometry path: each frame is encoded in prepare(); its pair outputs equal the whole-pair forward's."""
    import torch

    from hd2reg_ros.model.hd2reg import HD2RegNet

    src, tgt, _ = pair
    torch.manual_seed(0)
    model = HD2RegNet(ModelConfig.lidar(first_feats_dim=16, gnn_feats_dim=32, neighbor_limits=[30] * 4)).eval()
    reg = HD2RegRegistrar(Config(), model=model)
    a, b = reg.prepare(src), reg.prepare(tgt)
    assert a.encoding is not None and {"pyramid", "encoder"} <= set(a.timings_ms)
    reused_s, reused_t, timings = reg.features(a, b)
    assert "pyramid" not in timings  # nothing but the pair part ran
    for frame in (a, b):
        frame.pyramid = frame.encoding = None
    full_s, full_t, _ = reg.features(a, b)
    for key in full_s:
        np.testing.assert_allclose(reused_s[key], full_s[key], atol=1e-5)
        np.testing.assert_allclose(reused_t[key], full_t[key], atol=1e-5)


def test_a_result_departing_from_the_prior_is_cross_checked_from_the_prior(pair):
    """Descriptors that encode a wrong pose (2 m off): alone, the pipeline lands on it; with the right prior as
    ``initial_guess`` GICP also runs from the prior and the better-supported (right) pose is kept."""
    src, tgt, T_gt = pair
    T_bad = transform_from_pose([2.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]) @ T_gt
    fs, ft = oracle_outputs(src, tgt, T_bad, np.random.default_rng(0), outlier_fraction=0.3, radius=0.5)
    alone = matcher(acceptance={"enabled": False}).register_features(src, tgt, fs, ft)
    assert alone.success and rte_m(alone.T_target_source, T_gt) > 1.0
    # The calibrated acceptance (test_acceptance.py) rejects that wrong pose on its own.
    assert matcher().register_features(src, tgt, fs, ft).reason.startswith("acceptance: ")
    prior = random_transform(np.random.default_rng(3), max_angle_deg=1.0, max_translation=0.2) @ T_gt
    checked = matcher().register_features(src, tgt, fs, ft, initial_guess=prior)
    assert checked.counts["from_initial_guess"] == 1
    assert rre_deg(checked.T_target_source, T_gt) < 0.05 and rte_m(checked.T_target_source, T_gt) < 0.01
    # The paper's pipeline (no GICP) stays global: the guess changes nothing.
    plain = matcher(refine="none").register_features(src, tgt, fs, ft, initial_guess=prior)
    assert rte_m(plain.T_target_source, T_gt) > 1.0


def test_a_result_that_agrees_with_the_prior_costs_no_second_refinement(pair, monkeypatch):
    src, tgt, T_gt = pair
    fs, ft = oracle_outputs(src, tgt, T_gt, np.random.default_rng(0), outlier_fraction=0.5)
    m = matcher()
    calls = []
    import hd2reg_ros.registration.hd2reg_registrar as registrar_module

    monkeypatch.setattr(registrar_module, "gicp_align", lambda *a: calls.append(1) or gicp_align(*a))
    result = m.register_features(src, tgt, fs, ft, initial_guess=T_gt)
    assert result.success and result.counts["from_initial_guess"] == 0 and len(calls) == 1


def test_registration_threads_reach_the_neighbour_searches_gicp_and_torch(pair, monkeypatch):
    import small_gicp
    import torch

    import hd2reg_ros.model.pyramid as pyramid_module
    from hd2reg_ros.model.hd2reg import HD2RegNet

    src, tgt, _ = pair
    seen = {"workers": set(), "gicp": set()}
    radius_index = pyramid_module.RadiusIndex
    align = small_gicp.align

    def spy_index(*args):
        seen["workers"].add(args[2])
        return radius_index(*args)

    def spy_align(*args, **kwargs):
        seen["gicp"].add(kwargs["num_threads"])
        return align(*args, **kwargs)

    monkeypatch.setattr(pyramid_module, "RadiusIndex", spy_index)
    monkeypatch.setattr(small_gicp, "align", spy_align)
    threads_before = torch.get_num_threads()
    try:
        mc = ModelConfig.lidar(neighbor_limits=[20, 20, 20, 20])
        config = Config().with_overrides({"registration.threads": 1})
        registrar = HD2RegRegistrar(config, model=HD2RegNet(mc).eval(), model_config=mc)
        registrar.register(src, tgt)
        assert seen["workers"] == {1} and torch.get_num_threads() == 1
        fs, ft = oracle_outputs(src, tgt, pair[2], np.random.default_rng(0), outlier_fraction=0.5)
        registrar.register_features(src, tgt, fs, ft)
        assert seen["gicp"] == {1}
        registrar.config = Config()  # 0 = every core, read per call
        registrar.register_features(src, tgt, fs, ft)
        assert seen["gicp"] == {1, os.cpu_count()}
    finally:
        torch.set_num_threads(threads_before)


def test_when_the_most_supported_hypothesis_fails_a_distinct_next_one_is_verified(pair):
    """Decoy descriptors: most matches agree with a wrong transform (the ground maps onto itself under any yaw),
    fewer with the right one. One hypothesis: the wrong one fails the acceptance; with ``hd2reg.hypotheses`` the
    right one behind it is verified and returned."""
    src, tgt, T_gt = pair
    rng = np.random.default_rng(3)
    yaw = np.radians(100.0)
    turn = np.array([[np.cos(yaw), -np.sin(yaw), 0, 4.0], [np.sin(yaw), np.cos(yaw), 0, -3.0], [0, 0, 1, 0],
                     [0, 0, 0, 1.0]])
    T_wrong = T_gt @ turn
    fs, ft = oracle_outputs(src, tgt, T_gt, rng, outlier_fraction=0.9)
    d, j = cKDTree(tgt).query(transform_points(T_wrong, src))
    decoy = d < 0.4  # within the RANSAC distance of a target point under the wrong transform
    for key in ("f_low", "f_high"):
        fs[key][decoy] = ft[key][j[decoy]]
    one = matcher(hypotheses=1, keypoints=5000).register_features(src, tgt, fs, ft)
    assert not one.success and "acceptance" in one.reason, one.reason
    assert rre_deg(one.T_target_source, T_gt) > 5.0 or rte_m(one.T_target_source, T_gt) > 2.0  # the decoy won
    many = matcher(hypotheses=5, keypoints=5000).register_features(src, tgt, fs, ft)
    assert many.success, many.reason
    assert rre_deg(many.T_target_source, T_gt) < 0.1 and rte_m(many.T_target_source, T_gt) < 0.05
    assert many.counts["hypothesis"] >= 1 and many.counts["hypotheses_tried"] >= 2


def test_when_every_f_high_hypothesis_fails_the_f_low_matches_are_tried(pair):
    """F^H of every source point is a decoy (matches agree with a wrong turn only), F^L encodes the truth: the
    F^H stage is refused by the acceptance, the fallback on F^L of the same keypoints registers; switched off,
    the pair is reported as the F^H stage's failure, never a wrong pose."""
    src, tgt, T_gt = pair
    rng = np.random.default_rng(5)
    yaw = np.radians(100.0)
    turn = np.array([[np.cos(yaw), -np.sin(yaw), 0, 4.0], [np.sin(yaw), np.cos(yaw), 0, -3.0], [0, 0, 1, 0],
                     [0, 0, 0, 1.0]])
    fs, ft = oracle_outputs(src, tgt, T_gt, rng, outlier_fraction=0.5)
    d, j = cKDTree(tgt).query(transform_points(T_gt @ turn, src))
    decoy = d < 0.4
    fs["f_high"][decoy] = ft["f_high"][j[decoy]]
    fs["f_high"][~decoy] = -ft["f_high"][j[~decoy]]  # no F^H match of the right pose
    off = matcher(keypoints=5000, low_level_fallback=False).register_features(src, tgt, fs, ft)
    assert not off.success and "acceptance" in off.reason, off.reason
    assert "coarse_on_f_low" not in off.counts and "f_low_tried" not in off.counts
    on = matcher(keypoints=5000).register_features(src, tgt, fs, ft)
    assert on.success, on.reason
    assert rre_deg(on.T_target_source, T_gt) < 0.1 and rte_m(on.T_target_source, T_gt) < 0.05
    assert on.counts["coarse_on_f_low"] == 1 and on.timings_ms["high_level_attempt"] > 0.0
    # With a guess (odometry's prior) the F^H refusal stands: the prior bridges it, no second chance is taken.
    guided = matcher(keypoints=5000).register_features(src, tgt, fs, ft, initial_guess=np.eye(4))
    assert not guided.success and "f_low_tried" not in guided.counts and "coarse_on_f_low" not in guided.counts
    # Both levels decoyed: the F^H stage's failure is what is reported, with the fallback counted.
    fs["f_low"] = fs["f_high"].copy()
    ft["f_low"] = ft["f_high"].copy()
    both = matcher(keypoints=5000).register_features(src, tgt, fs, ft)
    assert not both.success and both.counts["f_low_tried"] == 1, both.reason
