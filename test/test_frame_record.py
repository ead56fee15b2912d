"""The per-frame record: ``hd2reg odometry`` writes ``frames.csv`` with one row per input frame (a rejected frame
with empty pose columns, a bridged one with its prediction), text fields CSV-quoted, and the registrar calls of
each step add up to the tracker's counter in both strategies."""

import numpy as np
import pytest

from hd2reg_ros.cli import main
from hd2reg_ros.config import Config
from hd2reg_ros.data.kitti import write_kitti_sequence
from hd2reg_ros.eval.frame_record import COLUMNS, STEP_FIELDS, read_frames_csv, step_fields, write_frames_csv
from hd2reg_ros.odometry import OdometryStep, make_odometry, run_sequence
from hd2reg_ros.registration import factory
from test_odometry import SEC, GroundTruthRegistrar, cloud, step_x
from test_tracked_odometry import GroundTruthRegistrar as TrackedTruth
from test_tracked_odometry import scan, world  # noqa: F401 (world: the fixture)

# 7 frames 1 m apart at 10 Hz; frame 3 repeats frame 2's stamp (rejected), frame 4 follows 0.2 s after frame 2.
STAMPS = [0, 1, 2, 2, 4, 5, 6]
POSES = np.array([step_x(1.0 * i) for i in range(len(STAMPS))])


def test_odometry_writes_one_row_per_input_frame(tmp_path, monkeypatch, capsys):
    seq = write_kitti_sequence(tmp_path / "kitti", "00", ((cloud(i), None) for i in range(len(STAMPS))), POSES,
                               times_ns=np.array(STAMPS) * SEC // 10)
    # The registrar answers from the ground truth (frames told apart by a marker point) and fails 5 -> 4.
    registrar = GroundTruthRegistrar(POSES, plant={(5, 4): "planted failure"})
    monkeypatch.setattr(factory, "make_registrar", lambda config: registrar)
    out = tmp_path / "out"
    assert main(["odometry", str(seq), "--out", str(out), "--backend", "fpfh", "--strategy", "every_frame",
                 "--quiet"]) == 0
    assert "frames.csv}" in capsys.readouterr().out

    text = (out / "frames.csv").read_text()
    assert text.splitlines()[0] == ",".join(COLUMNS)
    rows = read_frames_csv(out / "frames.csv")
    assert [r["index"] for r in rows] == [str(i) for i in range(len(STAMPS))]
    assert [int(r["stamp_ns"]) for r in rows] == [s * SEC // 10 for s in STAMPS]
    assert [r["status"] for r in rows] == ["init", "ok", "ok", "rejected", "ok", "bridged", "ok"]
    assert [r["path"] for r in rows] == ["", "register", "register", "", "register", "predict", "register"]
    assert [r["registrar_calls"] for r in rows] == ["0", "1", "1", "0", "1", "1", "1"]
    assert "not after the previous frame's" in rows[3]["reason"] and rows[5]["reason"] == "planted failure"
    assert all(r["correction"] == "" for r in rows) and all(float(r["ms"]) >= 0 for r in rows)
    assert all(rows[3][k] == "" for k in ("x", "y", "z", "qx", "qy", "qz", "qw"))  # rejected: no pose
    for i in (0, 1, 2, 4, 5, 6):  # 1 m per 0.1 s; the bridged frame's prediction included
        r = rows[i]
        assert float(r["x"]) == pytest.approx(float(i), abs=1e-6) and float(r["qw"]) == pytest.approx(1.0)
        assert float(r["y"]) == pytest.approx(0.0, abs=1e-9) and float(r["qz"]) == pytest.approx(0.0, abs=1e-9)


def test_text_fields_are_quoted_and_read_back(tmp_path):
    reason = 'refuted, "large" correction\nsecond line'
    steps = [OdometryStep(5, "ok", np.eye(4), np.eye(4), path="track", registrar_calls=2,
                          correction="keyframe 123: 0.12 m / 0.3 deg", processing_ms=12.3456),
             OdometryStep(7, "rejected", None, None, reason)]
    assert set(step_fields(steps[0])) == set(STEP_FIELDS)
    rows = read_frames_csv(write_frames_csv(tmp_path / "frames.csv", steps, [10, 12]))
    assert [r["index"] for r in rows] == ["10", "12"] and rows[1]["reason"] == reason
    assert rows[0]["correction"] == "keyframe 123: 0.12 m / 0.3 deg" and rows[0]["ms"] == "12.346"
    assert rows[0]["registrar_calls"] == "2" and rows[0]["qw"] == "1.0" and rows[1]["x"] == ""
    with pytest.raises(ValueError):
        write_frames_csv(tmp_path / "bad.csv", steps, [1])


def test_every_frame_counters():
    registrar = GroundTruthRegistrar(POSES, plant={(5, 4): "planted failure"})
    odom = make_odometry(registrar, Config().with_overrides({"odometry.strategy": "every_frame"}))
    run = run_sequence(odom, [(s * SEC // 10, cloud(i)) for i, s in enumerate(STAMPS)], progress=False)
    assert len(run.steps) == len(STAMPS) and run.steps[3].T_world_frame is None and run.steps[3].result is None
    c = odom.counters
    assert c["registrar_calls"] == len(registrar.calls) == sum(s.registrar_calls for s in run.steps) == 5
    assert (c["frames"], c["init"], c["ok"], c["bridged"], c["rejected"], c["lost"]) == (5, 1, 4, 1, 1, 0)
    odom.reset()
    assert odom.counters["registrar_calls"] == 0 and odom.counters["ok"] == 0


def test_tracked_registrar_calls_per_step_add_up(world):  # noqa: F811
    """A 0.5 s hole (beyond track_gap_check_sec: the registrar checks the frame after it) and keyframes every
    metre (sync checks): the per-step counts sum to the tracker's counter."""
    config = Config().with_overrides({"odometry.keyframe_check": "sync", "odometry.keyframe_distance_m": 1.0})
    registrar = TrackedTruth(world, config)
    odom = make_odometry(registrar, config)
    frames = [i for i in range(14) if not 5 <= i < 10]
    run = run_sequence(odom, [(int(world[2][i]), scan(world, i)) for i in frames], progress=False)
    assert len(run.steps) == len(frames)
    assert sum(s.registrar_calls for s in run.steps) == odom.counters["registrar_calls"] == len(registrar.calls) > 0
    assert run.steps[frames.index(10)].registrar_calls >= 1  # the frame after the hole
