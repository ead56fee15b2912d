"""Every JSON the CLI prints is strict JSON (RFC 8259): no NaN/Infinity tokens, which jq and other strict parsers
reject. ``hd2reg register`` on an empty, an all-NaN and a good pair reports success/failure, never a traceback."""

import json
import math

import numpy as np
import pytest

from hd2reg_ros.cli import main
from hd2reg_ros.data.json_strict import dumps_strict, json_safe
from hd2reg_ros.data.cloud_io import write_points
from hd2reg_ros.geometry.se3 import invert, random_transform, rre_deg, rte_m, transform_points
from scene_helpers import structured_scene


def _reject_constant(name):
    raise ValueError(f"non-strict JSON token {name}")


def strict_loads(text: str):
    """json.loads that refuses NaN, Infinity and -Infinity (Python's json accepts them by default)."""
    return json.loads(text, parse_constant=_reject_constant)


def _run(argv, capsys):
    rc = main(argv)
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    return rc, captured


@pytest.fixture(scope="module")
def clouds(tmp_path_factory):
    """An empty, an all-NaN and a good source/target pair, written as .bin, .pcd and .ply."""
    root = tmp_path_factory.mktemp("clouds")
    rng = np.random.default_rng(7)
    # The acceptance reads a cloud as a scan from its origin (its free-space test): the origin 1.73 m above the
    # ground, where a vehicle's LiDAR sits, not inside the ground slab.
    scene = structured_scene(5) - [0.0, 0.0, 1.73]
    T_gt = random_transform(rng, max_angle_deg=15.0, max_translation=2.0)
    files = {
        "empty_bin": write_points(root / "empty.bin", np.zeros((0, 3))),
        "nan_pcd": write_points(root / "nan.pcd", np.full((500, 3), np.nan)),
        "nan_bin": write_points(root / "nan.bin", np.full((500, 3), np.nan)),
        "src_ply": write_points(root / "src.ply", transform_points(invert(T_gt), scene[::4])),
        "tgt_pcd": write_points(root / "tgt.pcd", scene[1::4]),
    }
    # open3d cannot write a 0-point .pcd/.ply; a valid empty PLY is just a header.
    empty_ply = root / "empty.ply"
    empty_ply.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                         "property float z\nend_header\n")
    files["empty_ply"] = empty_ply
    return files, T_gt


@pytest.mark.parametrize("src, tgt", [("empty_bin", "tgt_pcd"), ("src_ply", "empty_ply"), ("nan_pcd", "tgt_pcd"),
                                      ("src_ply", "nan_bin"), ("empty_bin", "nan_pcd")])
def test_register_failure_prints_strict_json(clouds, src, tgt, capsys):
    files, _ = clouds
    rc, captured = _run(["register", str(files[src]), str(files[tgt]), "--backend", "fpfh"], capsys)
    summary = strict_loads(captured.out)
    assert rc == 1 and summary["success"] is False and summary["reason"]
    assert summary["inlier_rmse"] is None  # NaN in the result, null in the JSON
    assert summary["T_target_source"] == np.eye(4).tolist()


def test_register_failure_hd2reg_backend_prints_strict_json(clouds, capsys):
    files, _ = clouds
    rc, captured = _run(["register", str(files["empty_bin"]), str(files["nan_pcd"])], capsys)
    summary = strict_loads(captured.out)
    assert rc == 1 and summary["success"] is False and summary["backend"] == "hd2reg"
    assert summary["inlier_rmse"] is None


def test_register_good_pair_prints_strict_json(clouds, tmp_path, capsys):
    files, T_gt = clouds
    out = tmp_path / "T.txt"
    # The scene's points cover every surface, also those hidden from the origin, and each cloud keeps a quarter of
    # them: not a scan, so the free-space test is off (the README's advice for maps and fused clouds); on, the
    # right pose has 0.036 (> 0.03).
    config = tmp_path / "not_a_scan.yaml"
    config.write_text("acceptance:\n  fpfh_max_free_space_violation: 0.0\n")
    rc, captured = _run(["register", str(files["src_ply"]), str(files["tgt_pcd"]), "--backend", "fpfh",
                         "--config", str(config), "--out", str(out)], capsys)
    summary = strict_loads(captured.out)
    assert rc == 0 and summary["success"] is True, summary["reason"]
    assert isinstance(summary["inlier_rmse"], float) and math.isfinite(summary["inlier_rmse"])
    T = np.array(summary["T_target_source"])
    np.testing.assert_allclose(np.loadtxt(out), T, atol=1e-12)
    assert rre_deg(T, T_gt) < 0.5 and rte_m(T, T_gt) < 0.1


def test_register_unreadable_file_is_an_error_not_a_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.pcd"
    bad.write_text("not a pcd")
    rc, captured = _run(["register", str(bad), str(bad), "--backend", "fpfh"], capsys)
    assert rc == 2 and "hd2reg register: error:" in captured.err
    assert "{" not in captured.out  # no summary (open3d may still print its own warnings there)


def test_config_and_model_info_print_strict_json(capsys):
    assert main(["config"]) == 0
    assert strict_loads(capsys.readouterr().out)
    assert main(["model-info", "lidar"]) == 0
    assert strict_loads(capsys.readouterr().out)["parameters"] > 0


def test_json_safe_maps_every_non_finite_to_null():
    value = {"a": float("nan"), "b": [np.float32("inf"), -math.inf, 1.5], "c": (np.float64(2.0), np.int64(3)),
             "d": np.array([np.nan, 1.0]), "e": {"f": np.bool_(True), "g": None, "h": "NaN"}}
    text = dumps_strict(value, sort_keys=True)
    assert strict_loads(text) == {"a": None, "b": [None, None, 1.5], "c": [2.0, 3], "d": [None, 1.0],
                                  "e": {"f": True, "g": None, "h": "NaN"}}
    assert json_safe(float("-inf")) is None
    with pytest.raises(ValueError):
        strict_loads(json.dumps(float("nan")))  # the parser used here really is strict


@pytest.mark.parametrize("frame_ms", [[np.nan, np.nan, np.nan], [], [0.0, 0.0, 0.0]])
def test_odometry_metrics_json_is_strict(tmp_path, frame_ms):
    # metrics.json of `hd2reg odometry` / `hd2reg replay`: NaN timings (e.g. unanswered replay frames), no frames,
    # zero time and too short a trajectory for drift all come out as null, never NaN/Infinity.
    from hd2reg_ros.eval.odometry_report import write_odometry_outputs

    n = len(frame_ms)
    poses = np.tile(np.eye(4), (n, 1, 1))
    if n:
        poses[:, 0, 3] = np.arange(n) * 0.5
    gt = poses.copy() if n else None
    metrics = write_odometry_outputs(tmp_path, np.arange(n, dtype=np.int64), poses, gt, None, np.array(frame_ms),
                                     extra={"backend": "test"})
    on_disk = strict_loads((tmp_path / "metrics.json").read_text())
    assert on_disk["mean_ms"] == (0.0 if n and not np.isnan(frame_ms).any() else None)
    assert on_disk["hz"] is None and on_disk["drift_t_pct"] is None
    assert on_disk == json_safe(metrics)
