"""register_node's parameters at run time, in process (no subprocess, no executor): each key is either applied by
the worker from the next frame (rebuilding what depends on it) or read-only and refused with a message.

``node.set_parameters`` runs the same callback the ``~/set_parameters`` service does; the worker thread applies
what it accepted. The DDS round trip through the service is in test_register_node_dds.py.
"""

import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.parameter import Parameter  # noqa: E402

from hd2reg_ros.config import Config, flatten  # noqa: E402
from hd2reg_ros.odometry import REJECTED, OdometryStep  # noqa: E402
from hd2reg_ros.registration.preprocess import clean_cloud  # noqa: E402
from hd2reg_ros.ros import register_node as rn  # noqa: E402

from scene_helpers import structured_scene  # noqa: E402

BASE_NS = 1_700_000_000_000_000_000


@pytest.fixture
def ros(node_factory):
    return node_factory


def set_param(node, name, value):
    return node.set_parameters([Parameter(name, value=value)])[0]


def wait_for(cond, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.02)
    return cond()


def frame(i, xyz):
    return rn._Frame(BASE_NS + i * 100_000_000, "velodyne", xyz)


def test_read_only_keys_are_exactly_node_and_backend_and_refused_with_a_message(ros):
    node = ros()
    names = flatten(Config())
    read_only = sorted(n for n in names if node.describe_parameter(n).read_only)
    assert read_only == sorted(n for n in names if n.startswith("node.") or n == "registration.backend")
    for name, value in (("registration.backend", "hd2reg"), ("node.input_topic", "other_points"),
                        ("node.queue_size", 8), ("node.base_frame", "")):
        before = node.get_parameter(name).value
        result = set_param(node, name, value)
        assert not result.successful and "read-only" in result.reason and name in result.reason, result.reason
        assert node.get_parameter(name).value == before
        assert "read-only" in node.describe_parameter(name).description  # ros2 param describe says why
    assert set_param(node, "use_sim_time", True).successful  # rclpy's own parameter is not ours to refuse
    time.sleep(0.3)
    assert node.counters["parameter_updates"] == 0 and node.config.node.input_topic == "points"


def test_invalid_runtime_values_are_refused(ros, tmp_path):
    node = ros()
    text = tmp_path / "notes.txt"
    text.write_text("not a model")
    for name, value, says in (("preprocess.max_range", 0.5, "max_range"),  # below min_range: schema, not bounds
                              ("fpfh.voxel_size", -1.0, ""),  # descriptor range
                              ("hd2reg.checkpoint", str(tmp_path / "missing.pt"), "no file at"),
                              ("hd2reg.checkpoint", str(text), "not a checkpoint")):
        before = node.get_parameter(name).value
        result = set_param(node, name, value)
        assert not result.successful and says in result.reason, (name, result.reason)
        assert node.get_parameter(name).value == before
    time.sleep(0.3)
    assert node.counters["parameter_updates"] == 0


def test_preprocess_key_applies_from_the_next_frame_and_each_cloud_is_cleaned_once(ros, monkeypatch):
    calls = []

    def counting(xyz, config, rng=None, _clean=clean_cloud):
        calls.append(len(xyz))
        return _clean(xyz, config, rng)

    import importlib

    from hd2reg_ros.odometry import Odometry

    odometry_module = importlib.import_module(Odometry.__module__)  # where every tracker cleans (FrameTracker)
    monkeypatch.setattr(odometry_module, "clean_cloud", counting)
    monkeypatch.setattr(rn, "clean_cloud", counting)
    node = ros()
    scene = structured_scene(3)
    assert set_param(node, "preprocess.min_points", 1_000_000).successful
    assert wait_for(lambda: node.config.preprocess.min_points == 1_000_000)
    assert node.odometry.config.preprocess.min_points == 1_000_000  # the odometry reads the same config
    node._enqueue(frame(0, scene))
    assert wait_for(lambda: node.counters["processed"] == 1)
    assert node.reject_reasons == {"too few points": 1} and node.counters["rejected"] == 1
    usable = clean_cloud(scene, node.config.preprocess).n_points
    assert node.last_error == f"too few points ({usable}) to start the odometry"
    assert calls == [len(scene)]  # cleaned once, by the odometry
    assert node.counters["parameter_updates"] == 1 and node.counters["resets"] == 0


def test_too_few_points_after_the_first_frame_is_rejected_not_bridged(ros):
    node = ros(**{"preprocess.min_points": 1000})
    scene = structured_scene(4)
    node._enqueue(frame(0, scene))
    node._enqueue(frame(1, scene[:500]))
    assert wait_for(lambda: node.counters["processed"] == 2)
    usable = clean_cloud(scene[:500], node.config.preprocess).n_points
    assert node.reject_reasons == {"too few points": 1} and node.last_error == f"too few points ({usable})"
    assert node.odometry.counters["frames"] == 0 and not node.odometry.motion.known  # its state is untouched


def test_seed_applies_from_the_next_frame_without_a_restart(ros):
    node = ros(**{"preprocess.max_points": 1000})
    seen = []
    prepare = node.odometry.registrar.prepare
    node.odometry.registrar.prepare = lambda xyz: seen.append(xyz.copy()) or prepare(xyz)
    assert set_param(node, "registration.seed", 7).successful
    assert wait_for(lambda: node.counters["parameter_updates"] == 1)
    scene = structured_scene(5)
    node._enqueue(frame(0, scene))
    assert wait_for(lambda: len(seen) == 1)
    expected = clean_cloud(scene, node.config.preprocess, np.random.default_rng(7)).xyz
    np.testing.assert_array_equal(seen[0], expected)  # the cap drew with the new seed (not the start-up 0)
    assert not np.array_equal(seen[0], clean_cloud(scene, node.config.preprocess, np.random.default_rng(0)).xyz)
    assert node.counters["resets"] == 0
    assert node.odometry.registrar.config.registration.seed == 7  # RANSAC seeds read per call


def test_fpfh_preparation_keys_restart_the_odometry_and_matching_keys_do_not(ros):
    node = ros()
    registrar = node.odometry.registrar
    assert set_param(node, "fpfh.ransac_distance", 0.8).successful
    assert wait_for(lambda: node.counters["parameter_updates"] == 1)
    assert registrar.config.fpfh.ransac_distance == 0.8 and node.counters["resets"] == 0
    assert set_param(node, "fpfh.voxel_size", 0.6).successful
    assert wait_for(lambda: node.counters["parameter_updates"] == 2)
    assert node.counters["resets"] == 1 and node.reject_reasons == {"FPFH preparation changed": 1}
    assert node.odometry.registrar is registrar and registrar.config.fpfh.voxel_size == 0.6


def test_odometry_step_registers_every_kth_frame(ros):
    node = ros()
    added = []
    node.odometry.add = lambda stamp, xyz, times=None: added.append(stamp) or OdometryStep(stamp, REJECTED, None,
                                                                                            None, "fake")
    assert set_param(node, "odometry.step", 2).successful
    assert wait_for(lambda: node.config.odometry.step == 2)
    xyz = np.zeros((10, 3))
    for i in range(5):
        node._enqueue(frame(i, xyz))
    assert wait_for(lambda: node.counters["processed"] == 5)
    assert added == [frame(i, xyz).stamp_ns for i in (0, 2, 4)] and node.counters["skipped"] == 2


def test_checkpoint_change_rebuilds_the_registrar_in_the_worker(ros, tmp_path, monkeypatch):
    import threading

    torch = pytest.importorskip("torch")
    from hd2reg_ros.model.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
    from hd2reg_ros.registration.hd2reg_registrar import SHIPPED_CHECKPOINT

    node = ros(**{"registration.backend": "hd2reg"})
    old = node.odometry.registrar
    model, mc = model_from_checkpoint(load_checkpoint(SHIPPED_CHECKPOINT))
    name, weight = next(iter(model.state_dict().items()))
    with torch.no_grad():
        weight.mul_(0.5)  # a different model: observable in the rebuilt registrar
    other = save_checkpoint(tmp_path / "other.pt", model, mc)

    builders = []
    make_registrar = rn.make_registrar
    monkeypatch.setattr(rn, "make_registrar",
                        lambda config: builders.append(threading.current_thread().name) or make_registrar(config))
    assert set_param(node, "hd2reg.checkpoint", str(other)).successful
    assert wait_for(lambda: node.counters["registrar_rebuilds"] == 1, 30)
    assert builders == ["hd2reg-worker"]  # loaded by the worker, never by the parameter callback
    new = node.odometry.registrar
    assert new is not old and node.config.hd2reg.checkpoint == str(other)
    torch.testing.assert_close(new.model.state_dict()[name], weight)
    assert node.counters["resets"] == 1 and node.reject_reasons == {"registrar rebuilt": 1}

    # A zip archive that is not a checkpoint passes the callback's cheap check; the worker keeps the working model.
    bogus = tmp_path / "bogus.pt"
    torch.save({"weights": torch.zeros(3)}, bogus)
    assert set_param(node, "hd2reg.checkpoint", str(bogus)).successful
    assert wait_for(lambda: node.counters["rebuild_failures"] == 1, 30)
    assert node.odometry.registrar is new and node.config.hd2reg.checkpoint == str(other)
    assert "registrar rebuild failed" in node.last_error and str(other) in node.last_error
    # Another key changes: applied, and the failed model is not retried.
    assert set_param(node, "hd2reg.keypoints", 500).successful
    assert wait_for(lambda: node.config.hd2reg.keypoints == 500)
    time.sleep(0.3)
    assert node.counters["rebuild_failures"] == 1 and node.counters["registrar_rebuilds"] == 1
    assert node.odometry.registrar is new and new.config.hd2reg.keypoints == 500
    if not torch.cuda.is_available():
        result = set_param(node, "hd2reg.device", "cuda")
        assert not result.successful and "hd2reg.device" in result.reason and "CUDA" in result.reason


def test_every_node_key_is_read_by_the_node(ros, monkeypatch):
    """The node.* half of test_config_keys.py: trace the schema reads while a consecutive-mode node starts,
    registers two clouds and publishes diagnostics, while a pair-mode node starts and registers one pair, and
    while a live-mode node starts (node.queue_size bounds the live work queue only)."""
    from config_trace import trace_reads

    reads = trace_reads(monkeypatch)
    scene = structured_scene(6)
    node = ros()
    node._enqueue(frame(0, scene))
    node._enqueue(frame(1, scene))
    assert wait_for(lambda: node.counters["processed"] == 2)
    node._publish_diagnostics()
    pair = ros(**{"node.mode": "pair"})
    pair._enqueue((frame(2, scene), frame(2, scene)))
    assert wait_for(lambda: pair.counters["processed"] == 1)
    ros(**{"node.offline": False})
    keys = {k for k in flatten(Config()) if k.startswith("node.")}
    assert keys - reads == set(), f"node keys the node never reads: {sorted(keys - reads)}"


def test_the_strategy_key_builds_a_new_tracker_and_restarts(ros):
    from hd2reg_ros.odometry import Odometry, TrackedOdometry

    node = ros()
    assert isinstance(node.odometry, TrackedOdometry)  # the default
    registrar = node.odometry.registrar
    assert set_param(node, "odometry.strategy", "every_frame").successful
    assert wait_for(lambda: node.counters["parameter_updates"] == 1)
    assert isinstance(node.odometry, Odometry) and node.odometry.registrar is registrar  # the model is kept
    assert node.counters["resets"] == 1 and node.config.odometry.strategy == "every_frame"
    assert set_param(node, "odometry.keyframe_distance_m", 30.0).successful  # read per frame: no new tracker
    assert wait_for(lambda: node.counters["parameter_updates"] == 2)
    assert node.counters["resets"] == 1
