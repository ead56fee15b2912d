"""Synthetic world that moves and is not flat: traffic with per-point labels, rough terrain, dense vegetation, body
vibration; the defaults stay as they were."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hd2reg_ros.data.kitti import KittiSequence
from hd2reg_ros.data.synthetic import actors as actors_module
from hd2reg_ros.data.synthetic import scene as scene_module
from hd2reg_ros.data.synthetic import world as world_module
from hd2reg_ros.data.synthetic.actors import Traffic
from hd2reg_ros.data.synthetic.labels import encode_labels, read_instances, read_labels
from hd2reg_ros.data.synthetic.terrain import RoadTerrain
from hd2reg_ros.data.synthetic.world import (DYNAMIC_WORLD, SyntheticWorld, dynamic_pair, generate_sequence,
                                             load_traffic, load_world)
from hd2reg_ros.geometry.se3 import invert, transform_points
from hd2reg_ros.geometry.twist import exp_rt, sweep_twists

FRAMES = 6


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dyn_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_sequence(tmp_path_factory.mktemp("dyn"), frames=FRAMES, seed=21, sensor="vlp16", style="urban",
                             traffic=True, vibration=True, progress=False)


def _in_body_frame(traffic: Traffic, instance: np.ndarray, points_world: np.ndarray,
                   times_s: np.ndarray) -> np.ndarray:
    """(N, 3) world points of actors ``instance`` (N,) (>= 1) at drive times (N,) -> their actors' body frames."""
    out = np.empty_like(points_world)
    for k in np.unique(instance):
        sel = instance == k
        for t in np.unique(times_s[sel]):
            at = sel & (times_s == t)
            T, active = traffic.poses(np.array([t]), np.array([k - 1]))
            assert active[0, 0]
            out[at] = transform_points(invert(T[0, 0]), points_world[at])
    return out


def _inside(traffic: Traffic, instance: np.ndarray, body: np.ndarray, tol: float) -> np.ndarray:
    """Whether body-frame points lie in their actor's box (footprint x height), grown by ``tol``."""
    size = np.array([[a.length, a.width, a.height] for a in traffic.actors])[instance - 1]
    return ((np.abs(body[:, 0]) <= 0.5 * size[:, 0] + tol) & (np.abs(body[:, 1]) <= 0.5 * size[:, 1] + tol)
            & (body[:, 2] >= -tol) & (body[:, 2] <= size[:, 2] + tol))


def test_defaults_do_not_touch_the_new_code(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The default path is today's: explicit static options give the same files, no actor / terrain / vegetation /
    vibration code runs, and nothing new is written."""
    explicit = generate_sequence(tmp_path / "explicit", frames=3, seed=7, sensor="vlp16", progress=False,
                                 traffic=False, terrain="gentle", vegetation="normal", vibration=False)

    def boom(*args: object, **kwargs: object) -> None:
        raise AssertionError("the default path called opt-in code")

    monkeypatch.setattr(world_module, "build_traffic", boom)
    monkeypatch.setattr(world_module, "vibrate", boom)
    monkeypatch.setattr(Traffic, "cast", boom)
    monkeypatch.setattr(RoadTerrain, "random", boom)
    monkeypatch.setattr(scene_module, "_dense_vegetation", boom)
    monkeypatch.setattr(scene_module._MeshBuilder, "remove_along", boom)
    default = generate_sequence(tmp_path / "default", frames=3, seed=7, sensor="vlp16", progress=False)
    assert _files(default.parent.parent) == _files(explicit.parent.parent)
    assert not (default / "labels").exists()
    meta = json.loads((default / "synthetic.json").read_text())
    assert set(meta["world"]) == {"seed", "style", "sensor", "flat_ground", "length_m"} and "traffic" not in meta
    assert np.array_equal(read_labels(default, 1), np.zeros(len(KittiSequence(default).scan(1)[0]), np.uint8))


def test_an_actor_never_nearer_leaves_the_static_scan() -> None:
    """The merged cast is the static one where no actor is nearer: same points, same generator draws. A car in
    reach but buried 20 m below the road is cast (slices and all) and never wins a ray."""
    world = SyntheticWorld(3, style="road", sensor="vlp16", length_m=150.0)
    poses, times_ns = world.trajectory(3, np.random.default_rng(0))
    s, lateral = Traffic([], world.path_xy, world.scene.ground).road.project(poses[1:2, :2, 3])
    buried = actors_module.Actor("car", 4.5, 1.8, 1.5, 0.5, actors_module.Motion(s0=float(s[0]), v=10.0),
                                 lateral=float(lateral[0]), lift=-20.0)
    traffic = Traffic([buried], world.path_xy, world.scene.ground)
    for twist in (None, sweep_twists(poses, times_ns)[1]):
        xyz, intensity, tau = world.scan_timed(poses[1], np.random.default_rng(5), twist)
        xyz2, intensity2, tau2, instance = world.scan_labelled(poses[1], np.random.default_rng(5), traffic, 0.0,
                                                               twist)
        assert np.array_equal(xyz, xyz2) and np.array_equal(intensity, intensity2) and np.array_equal(tau, tau2)
        assert not instance.any()
    # Lifted back onto the road, the same car is seen and labelled.
    seen = Traffic([actors_module.Actor(**{**buried.__dict__, "lift": 0.0})], world.path_xy, world.scene.ground)
    assert world.scan_labelled(poses[1], np.random.default_rng(5), seen, 0.0)[3].sum() > 20


def test_labels_align_and_actors_move(dyn_seq: Path) -> None:
    seq = KittiSequence(dyn_seq)
    world, T_world_lidar0 = load_world(dyn_seq)
    traffic = load_traffic(dyn_seq, world)
    assert world.traffic and world.vibration and len(traffic) > 5
    kinds = {a.kind for a in traffic.actors}
    assert {"car", "pedestrian"} <= kinds
    times = seq.times_ns * 1e-9
    centroids: dict[int, list[np.ndarray]] = {}
    for i in range(len(seq)):
        xyz, _ = seq.scan(i)
        labels, instance = read_labels(dyn_seq, i), read_instances(dyn_seq, i)
        assert labels.dtype == np.uint8 and len(labels) == len(xyz) == len(instance)  # one label per point
        assert np.array_equal(labels, (instance > 0).astype(np.uint8))
        moving = labels == 1
        assert 20 < moving.sum() < 0.5 * len(xyz)
        world_pts = transform_points(T_world_lidar0 @ seq.poses_lidar[i], xyz)
        # Static points lie on the static scene under the GT pose (the vibrated pose is exact)...
        assert np.median(world.scene.distance(world_pts[~moving])) < 0.01
        # ... moving ones on their actors at the scan's stamp, not on the static scene.
        body = _in_body_frame(traffic, instance[moving], world_pts[moving], np.full(moving.sum(), times[i]))
        assert _inside(traffic, instance[moving], body, tol=0.1).all()
        assert np.median(world.scene.distance(world_pts[moving])) > 0.3
        for k in np.unique(instance[moving]):
            if (instance == k).sum() >= 10:
                centroids.setdefault(int(k), []).append(world_pts[instance == k].mean(axis=0))
    # The lead car (actor 0) drives ahead in the world frame between frames.
    lead = traffic.actors[0]
    assert lead.kind in ("car", "van") and lead.motion.knots_t and 1 in centroids
    track = np.array(centroids[1])
    assert len(track) == FRAMES and np.linalg.norm(track[-1] - track[0]) > 2.0
    # Static points of scans 0.5 s apart coincide under the GT poses (to the VLP-16's ring spacing; exactly: on the
    # scene's surfaces, above); the lead car's do not, by metres.
    a, _ = seq.scan(0)
    b, _ = seq.scan(FRAMES - 1)
    la, lb = read_labels(dyn_seq, 0), read_labels(dyn_seq, FRAMES - 1)
    a_w = transform_points(seq.poses_lidar[0], a)
    b_w = transform_points(seq.poses_lidar[FRAMES - 1], b)
    near = np.linalg.norm(b[:, :2], axis=1) < 30.0
    static_gap = np.median(cKDTree(a_w[la == 0]).query(b_w[(lb == 0) & near])[0])
    lead_a = a_w[read_instances(dyn_seq, 0) == 1]
    lead_gap = np.median(cKDTree(lead_a).query(b_w[read_instances(dyn_seq, FRAMES - 1) == 1])[0])
    assert static_gap < 0.4 and lead_gap > max(1.0, 5.0 * static_gap), (static_gap, lead_gap)


def test_motion_distorted_actors_are_cast_per_time_slice() -> None:
    """With a twist, each moving point lies on its actor posed at its ray's time slice; with 16 slices per 0.1 s
    that is within v * 3 ms of the pose at its exact firing time."""
    world = SyntheticWorld(22, style="urban", sensor="vlp16", length_m=SyntheticWorld.length_for_frames(4),
                           traffic=True)
    rng = np.random.default_rng(3)
    poses, times_ns = world.trajectory(4, rng, speed=15.0)
    traffic = world.traffic_for(poses, times_ns, rng)
    twist = sweep_twists(poses, times_ns)[1]
    xyz, _, tau, instance = world.scan_labelled(poses[1], rng, traffic, times_ns[1] * 1e-9, twist)
    moving = instance > 0
    assert moving.sum() > 20
    R, t = exp_rt(twist[None] * tau[moving, None])
    in_stamp = np.einsum("nij,nj->ni", R, xyz[moving]) + t  # exp(tau xi) @ p: the frame at the sweep's start
    world_pts = transform_points(poses[1], in_stamp)
    slices = np.minimum((tau[moving] / world.sensor.period_s * 16).astype(int), 15)
    slice_time = times_ns[1] * 1e-9 + (slices + 0.5) * world.sensor.period_s / 16
    body = _in_body_frame(traffic, instance[moving], world_pts, slice_time)
    assert _inside(traffic, instance[moving], body, tol=0.1).all()
    # Cast at the stamp instead, the fast actors' points would miss their boxes by up to v * 0.1 s.
    body_at_stamp = _in_body_frame(traffic, instance[moving], world_pts, np.full(moving.sum(), times_ns[1] * 1e-9))
    assert not _inside(traffic, instance[moving], body_at_stamp, tol=0.1).all()


def test_rough_terrain_relief_grade_and_vehicle_attitude() -> None:
    gentle = SyntheticWorld(0, style="urban", sensor="vlp16", length_m=SyntheticWorld.length_for_frames(200))
    rough = SyntheticWorld(0, style="urban", sensor="vlp16", length_m=SyntheticWorld.length_for_frames(200),
                           terrain="rough")
    assert isinstance(rough.scene.ground, RoadTerrain)
    poses, _ = rough.trajectory(200, np.random.default_rng([0, 1]))
    relief = np.ptp(poses[:, 2, 3])
    assert relief >= 3.0, relief  # metres over the drive, where the gentle world has decimetres
    assert np.ptp(gentle.trajectory(200, np.random.default_rng([0, 1]))[0][:, 2, 3]) < 0.5 * relief
    # The road's grade stays within 9 %; the vehicle pitches with it (as much as 3-6 deg).
    ground = rough.scene.ground
    z = ground.road_height(np.arange(0.0, ground.road.length, 1.0))
    assert 0.03 < np.abs(np.diff(z)).max() <= 0.0901
    tilt = np.degrees(np.arccos(poses[:, 2, 2]))
    assert 2.0 < tilt.max() < 7.0
    # Mounted on the body's z axis: the contact point below the sensor is on the road surface.
    contact = poses[:, :3, 3] - rough.sensor.mount_height * poses[:, :3, 2]
    np.testing.assert_allclose(contact[:, 2], ground.height(contact[:, :2]), atol=1e-6)
    # The ground mesh follows the heightfield on the road, and the terrain is continuous across it.
    v = rough.scene.meshes["ground"].vertex.positions.numpy().astype(np.float64)
    _, lateral = ground.road.project(v[:, :2])
    on_road = np.abs(lateral) < ground.inner
    np.testing.assert_allclose(v[on_road, 2], ground.height(v[on_road, :2]), atol=1e-3)
    xy = poses[:, :2, 3]
    step = np.abs(ground.height(xy + [0.01, 0.0]) - ground.height(xy))
    assert step.max() < 0.002


def test_dense_vegetation_adds_vegetation_and_keeps_the_rest() -> None:
    normal = SyntheticWorld(4, style="road", sensor="vlp16", length_m=200.0)
    dense = SyntheticWorld(4, style="road", sensor="vlp16", length_m=200.0, vegetation="dense")
    for kind in ("trees", "bushes", "hedges"):
        assert dense.scene.counts.get(kind, 0) > normal.scene.counts.get(kind, 0) + 5, kind
    others = {k: v for k, v in normal.scene.counts.items() if k not in ("trees", "bushes", "hedges")}
    assert all(dense.scene.counts[k] == v for k, v in others.items())
    for group, mesh in normal.scene.meshes.items():
        if group != "vegetation":  # the same scene otherwise, to the vertex
            assert np.array_equal(mesh.vertex.positions.numpy(), dense.scene.meshes[group].vertex.positions.numpy())


def test_traffic_clears_junctions_and_changes_nothing_else() -> None:
    static = SyntheticWorld(1, style="urban", sensor="vlp16", length_m=300.0)
    moving = SyntheticWorld(1, style="urban", sensor="vlp16", length_m=300.0, traffic=True)
    assert not static.scene.junctions and moving.scene.junctions
    for group in ("ground", "kerb"):
        assert np.array_equal(static.scene.meshes[group].vertex.positions.numpy(),
                              moving.scene.meshes[group].vertex.positions.numpy())
    assert all(moving.scene.counts.get(k, 0) <= n for k, n in static.scene.counts.items())
    assert moving.scene.counts["buildings"] < static.scene.counts["buildings"]
    road = Traffic([], moving.path_xy, moving.scene.ground).road
    for s in moving.scene.junctions:  # a way across for cars, beyond both sidewalks
        extent = actors_module._corridor(moving.scene, road, s, 1.4, 1.15)
        assert extent is not None and min(extent) >= moving.scene.edge + 3.0


def test_vibration_jitters_the_pose_a_little() -> None:
    calm = SyntheticWorld(5, style="road", sensor="vlp16", length_m=SyntheticWorld.length_for_frames(50))
    shaky = SyntheticWorld(5, style="road", sensor="vlp16", length_m=SyntheticWorld.length_for_frames(50),
                           vibration=True)
    a, _ = calm.trajectory(50, np.random.default_rng(9))
    b, _ = shaky.trajectory(50, np.random.default_rng(9))
    relative = invert(a) @ b  # the vibration in the body frame
    angle = np.degrees(np.arccos(np.clip((np.trace(relative[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert 0.1 < angle.max() < 0.36  # roll and pitch <= 0.25 deg each
    assert np.abs(relative[:, :2, 3]).max() < 1e-9 and 0.005 < np.abs(relative[:, 2, 3]).max() <= 0.015 + 1e-9
    assert np.abs(relative[:, 2, 0]).max() > 1e-3  # pitch

    def jerk(poses: np.ndarray) -> float:
        return float(np.abs(np.diff(np.arcsin(-poses[:, 2, 0]), 2)).max())  # second difference of pitch

    assert jerk(b) > 3.0 * jerk(a)  # frame to frame, not a slow sway


def test_deterministic_and_reloadable(dyn_seq: Path, tmp_path: Path) -> None:
    again = generate_sequence(tmp_path / "again", frames=FRAMES, seed=21, sensor="vlp16", style="urban",
                              traffic=True, vibration=True, progress=False)
    assert _files(again.parent.parent) == _files(dyn_seq.parent.parent)
    meta = json.loads((dyn_seq / "synthetic.json").read_text())
    assert meta["world"]["traffic"] is True and meta["world"]["vibration"] is True
    assert "terrain" not in meta["world"]  # only options that differ from the defaults
    world, _ = load_world(dyn_seq)
    assert load_traffic(dyn_seq, world).to_json() == meta["traffic"]
    other = generate_sequence(tmp_path / "other", frames=2, seed=22, sensor="vlp16", style="urban", traffic=True,
                              progress=False)
    assert (other / "labels" / "000000.label").read_bytes() != (dyn_seq / "labels" / "000000.label").read_bytes()
    # A static sequence written over a dynamic one leaves no stale labels behind.
    static = generate_sequence(tmp_path / "again", frames=2, seed=21, sensor="vlp16", progress=False)
    assert not (static / "labels").exists()
    with pytest.raises(ValueError, match="without traffic"):
        load_traffic(static)


def test_label_encoding() -> None:
    packed = encode_labels(np.array([0, 1, 7, 65535]))
    assert packed.dtype == np.uint32
    assert np.array_equal(packed & 0xFFFF, [0, 1, 1, 1]) and np.array_equal(packed >> 16, [0, 1, 7, 65535])
    with pytest.raises(ValueError):
        encode_labels(np.array([65536]))


def test_dynamic_pair_has_a_moving_car_in_the_overlap() -> None:
    pair = dynamic_pair(seed=2, sensor="vlp16", style="suburban", frames_apart=5)
    assert len(pair.source) == len(pair.source_labels) == len(pair.source_instances)
    assert len(pair.target) == len(pair.target_labels) == len(pair.target_instances)
    seen = set(np.unique(pair.source_instances[pair.source_instances > 0])) & set(
        np.unique(pair.target_instances[pair.target_instances > 0]))
    cars = [k for k in seen if pair.traffic.actors[k - 1].kind in ("car", "van")
            and min((pair.source_instances == k).sum(), (pair.target_instances == k).sum()) >= 30]
    assert cars
    np.testing.assert_allclose(pair.T_target_source, invert(pair.T_world_target) @ pair.T_world_source)
    # The same pair again, from its world: the static points lie on the scene under the GT poses.
    world = SyntheticWorld(2, style="suburban", sensor="vlp16", length_m=SyntheticWorld.length_for_frames(6),
                           traffic=True)
    again = dynamic_pair(seed=2, frames_apart=5, world=world)
    assert np.array_equal(again.source, pair.source) and np.array_equal(again.target_instances,
                                                                        pair.target_instances)
    for xyz, labels, T in ((pair.source, pair.source_labels, pair.T_world_source),
                           (pair.target, pair.target_labels, pair.T_world_target)):
        assert np.median(world.scene.distance(transform_points(T, xyz[labels == 0]))) < 0.01
    moved = transform_points(pair.T_target_source, pair.source)
    tree = cKDTree(pair.target[pair.target_labels == 0])
    near = (np.linalg.norm(pair.source[:, :2], axis=1) < 25.0) & (pair.source_labels == 0)
    static_gap = np.median(tree.query(moved[near])[0])
    assert static_gap < 0.5 * np.median(tree.query(pair.source[near])[0])  # GT beats identity
    k = cars[0]  # the car moved in the world: under the static GT it lands metres from where the target sees it
    gap = cKDTree(pair.target[pair.target_instances == k]).query(moved[pair.source_instances == k])[0]
    assert np.median(gap) > max(1.0, 3.0 * static_gap)


def test_synth_command_dynamic_flags(tmp_path: Path) -> None:
    from hd2reg_ros.cli import main

    assert main(["synth", str(tmp_path), "--frames", "2", "--seed", "23", "--sensor", "vlp16", "--style", "road",
                 "--dynamic", "--quiet"]) == 0
    seq_dir = tmp_path / "sequences" / "00"
    meta = json.loads((seq_dir / "synthetic.json").read_text())
    assert {k: meta["world"][k] for k in DYNAMIC_WORLD} == DYNAMIC_WORLD
    assert len(read_labels(seq_dir, 1)) == len(KittiSequence(seq_dir).scan(1)[0])
    world, _ = load_world(seq_dir)
    assert world.options == DYNAMIC_WORLD and isinstance(world.scene.ground, RoadTerrain)
