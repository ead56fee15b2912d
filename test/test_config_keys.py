"""Every key of the schema (and so of config/register_node.yaml) is read by the code path it documents.

Each section's attribute reads are traced while the real pipelines run: the odometry over a few frames with each
backend (HD2Reg with the shipped model) and each strategy, and pair registration with a prior. A key that nothing reads is a dead
key and fails here. The ``node.*`` keys are traced through a node started in-process (test/ros).
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from config_trace import SECTIONS, trace_reads
from hd2reg_ros.config import Config, flatten
from hd2reg_ros.geometry.se3 import make_transform, transform_points
from hd2reg_ros.odometry import make_odometry
from hd2reg_ros.registration.factory import make_registrar
from scene_helpers import structured_scene

CORE = ("preprocess", "registration", "fpfh", "hd2reg", "acceptance", "odometry")


def frames(n: int = 3):
    """A structured scene seen from a sensor moving 0.8 m and 1 deg per frame (sensor frames)."""
    world = structured_scene(5)
    rng = np.random.default_rng(0)
    for k in range(n):
        yaw = np.deg2rad(1.0 * k)
        T_world_sensor = make_transform(np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0],
                                                  [0, 0, 1]]), [0.8 * k, 0.0, 1.5])
        keep = rng.random(len(world)) > 0.6
        yield k * 100_000_000, transform_points(np.linalg.inv(T_world_sensor), world[keep])


def run_core(config: Config) -> None:
    registrar = make_registrar(config)
    for strategy in ("every_frame", "tracked"):
        odometry = make_odometry(registrar, config.with_overrides({"odometry.strategy": strategy}))
        clouds = []
        for stamp, xyz in frames(4):
            odometry.add(stamp, xyz)
            clouds.append(xyz)
        odometry.add(10**9, clouds[-1][:50])  # too few points: bridged by the prior (the rejection path)
        odometry.close()
    registrar.register(clouds[1], clouds[0], initial_guess=np.eye(4))


def test_the_tracer_sees_reads_and_only_reads(monkeypatch):
    reads = trace_reads(monkeypatch)
    config = Config()
    assert not reads  # building a config reads nothing
    flatten(config)  # the schema's own walk over every field is not a use
    assert not reads
    _ = config.fpfh.voxel_size
    assert reads == {"fpfh.voxel_size"}


# Read where frames are selected, not by the odometry (its motion model sees only the stamps): the CLI (below)
# and the node (test/ros/test_register_node_params.py registers with it).
FRAME_SELECTION = {"odometry.step"}


def test_every_core_key_is_read_by_its_pipeline(monkeypatch):
    reads = trace_reads(monkeypatch)
    run_core(Config().with_overrides({"registration.backend": "fpfh"}))
    run_core(Config().with_overrides({"registration.backend": "hd2reg", "registration.threads": 2}))
    keys = {k for k in flatten(Config()) if k.split(".")[0] in CORE} - FRAME_SELECTION
    assert keys - reads == set(), f"keys no code path reads: {sorted(keys - reads)}"


def test_frame_selection_keys_are_read_by_the_cli(monkeypatch, tmp_path):
    from hd2reg_ros.cli import main

    assert main(["synth", str(tmp_path / "kitti"), "--frames", "3", "--sensor", "vlp16", "--quiet"]) == 0
    reads = trace_reads(monkeypatch)
    assert main(["odometry", str(tmp_path / "kitti" / "sequences" / "00"), "--out", str(tmp_path / "odom"),
                 "--backend", "fpfh", "--step", "2", "--quiet"]) == 0
    assert FRAME_SELECTION <= reads


def test_the_node_yaml_holds_exactly_the_schema():
    with open("config/register_node.yaml", encoding="utf-8") as f:
        params = yaml.safe_load(f)["register_node"]["ros__parameters"]
    flat = {f"{g}.{k}": v for g, section in params.items() for k, v in section.items()}
    assert flat == {k: (list(v) if isinstance(v, tuple) else v) for k, v in flatten(Config()).items()}


@pytest.mark.parametrize("group", CORE)
def test_no_section_without_keys(group):
    assert SECTIONS[group].model_fields
