"""A seeded synthetic LiDAR world and KITTI-layout sequence generation.

``SyntheticWorld`` = road centreline + scene + sensor model. Trajectories and scans draw from a generator
passed in, so a training dataset can sample pairs on the fly; ``generate_sequence`` writes a whole drive in the
KITTI odometry layout (plus ``synthetic.json``, the recipe to rebuild the world and the world pose of scan 0).

Motion distortion (``generate_sequence(..., motion_distortion=True)``, ``hd2reg synth --motion-distortion``): every
sweep is recorded as a spinning sensor records it while it moves. The frame's stamp (times.txt) is the sweep's
*start*, as the Ouster, Velodyne, Livox and Hesai ROS drivers stamp a cloud, and its pose (poses/NN.txt) is the
sensor's pose at that instant. During the sweep the sensor moves with the constant twist xi_i that carries pose i
to pose i + 1 (the SE(3) interpolation of the drive; the last sweep keeps the twist before it), so a ray fired
tau seconds after the stamp leaves from ``P_i @ exp(tau xi_i)`` and its point is stored as measured, in the sensor
frame at tau. Ground truth per point: its firing time tau (``point_times/%06d.bin``, uint32 ns since the stamp,
see :mod:`..kitti`) and ``xi_i`` (``sweep_twists`` in ``synthetic.json``, body frame, per second):
``p_stamp = exp(tau xi_i) @ p`` exactly (:func:`point_poses`).

A moving, rough world (all opt-in; the defaults give byte-identical output to a world without these options):

- ``traffic=True``: moving cars and vans in both lanes (a lead car ahead of the ego in its lane), crossing traffic
  at junctions (cross streets every 120-250 m, cleared of the objects in their way: the only change traffic makes
  to the static scene), pedestrians and cyclists (:mod:`.actors`), drawn per drive
  (:meth:`SyntheticWorld.traffic_for`), ray cast at each ray's time (time slices) with motion distortion, at the
  stamp without. Every point gets a label, 0 static / 1 moving, and its actor's instance id
  (``labels/%06d.label``, :mod:`.labels`); ``synthetic.json`` stores the drive's actors (:func:`load_traffic`).
- ``terrain='rough'``: metres of relief, cuttings, embankments, banked bends (:mod:`.terrain`); the vehicle's pose
  follows the road's grade and cross slope, the sensor mounted along the body's z axis.
- ``vegetation='dense'``: more trees, bushes and hedges along the road (:mod:`.scene`).
- ``vibration=True``: body vibration of the vehicle, a fast +-0.25 deg roll / pitch and +-1.5 cm bounce
  (:func:`.trajectory.vibrate`); the ground-truth pose is the vibrated pose.

``hd2reg synth --dynamic`` (or ``**DYNAMIC_WORLD``) turns all four on. Each option draws from its own random stream
(world: ``[seed, 0]``; drive and sensor: ``[seed, 1]``; traffic: ``[seed, 2]``; terrain: ``[seed, 3]``;
vegetation: ``[seed, 4]``; junctions: ``[seed, 6]``), so e.g. a world with traffic has the same static scene (but for
its junctions) and the same drive as one without.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Literal, TypedDict

import numpy as np
from tqdm import tqdm

from ...geometry.se3 import invert
from ...geometry.twist import exp_rt, sweep_twists
from ..kitti import KittiSequence, write_kitti_sequence
from .actors import VEHICLES, Traffic, build_traffic
from .labels import LABELS_DIR, write_labels
from .scene import Scene, build_scene
from .sensor import SensorModel, get_sensor
from .trajectory import handheld_trajectory, road_centreline, vehicle_trajectory, vibrate

METADATA_FILE = "synthetic.json"
"""Written beside calib.txt by :func:`generate_sequence`."""

_END_MARGIN_M = 40.0  # drives stay this far from the road ends, so the first and last scans see a full scene
_MAX_SPEED = 15.0

Terrain = Literal["gentle", "rough"]
Vegetation = Literal["normal", "dense"]


class WorldOptions(TypedDict, total=False):
    """The opt-in options of :class:`SyntheticWorld` and :func:`generate_sequence` (module docstring)."""

    traffic: bool
    terrain: Terrain
    vegetation: Vegetation
    vibration: bool


DYNAMIC_WORLD: WorldOptions = {"traffic": True, "terrain": "rough", "vegetation": "dense", "vibration": True}
"""All options on: ``generate_sequence(out, **DYNAMIC_WORLD)``, ``hd2reg synth --dynamic``."""
_DEFAULT_OPTIONS: WorldOptions = {"traffic": False, "terrain": "gentle", "vegetation": "normal", "vibration": False}


class SyntheticWorld:
    """A ray-cast world along a random road: static by default, optionally with traffic, rough terrain, dense
    vegetation and body vibration (module docstring).

    Args:
        seed: seeds the road and the scene (nothing else); same arguments -> the same world.
        style: one of ``scene.STYLES`` (see :mod:`.scene`).
        sensor: preset name (``'hdl64'``, ``'vlp32'``, ``'vlp16'``) or a :class:`SensorModel`.
        flat_ground: the plane z = 0 instead of rolling terrain.
        length_m: road length; a drive of F frames at 10 Hz needs ``length_for_frames(F)``.
        traffic: drives in this world have moving actors (:meth:`traffic_for`, used by :func:`generate_sequence`);
            the scene gets junctions for the crossing traffic (``scene.junctions``; not on ``'campus'``).
        terrain: ``'gentle'`` (rolling, slopes <= 1.5 %) or ``'rough'`` (:mod:`.terrain`).
        vegetation: ``'normal'`` or ``'dense'``.
        vibration: :meth:`trajectory` adds body vibration to vehicle drives.

    A world pickles as its recipe and rebuilds on load (the ray caster itself cannot be pickled), so it can be
    handed to data-loader worker processes.
    """

    def __init__(self, seed: int, style: str = "urban", sensor: str | SensorModel = "hdl64",
                 flat_ground: bool = False, length_m: float = 500.0, *, traffic: bool = False,
                 terrain: Terrain = "gentle", vegetation: Vegetation = "normal", vibration: bool = False) -> None:
        self.seed = int(seed)
        self.style = style
        self.sensor = get_sensor(sensor)
        self.flat_ground = bool(flat_ground)
        self.length_m = float(length_m)
        self.traffic = bool(traffic)
        self.terrain: Terrain = terrain
        self.vegetation: Vegetation = vegetation
        self.vibration = bool(vibration)
        rng = np.random.default_rng([self.seed, 0])  # world stream, apart from the drives' streams
        self.path_xy: np.ndarray = road_centreline(rng, self.length_m)
        junctions = _junctions(np.random.default_rng([self.seed, 6]), self.length_m) \
            if self.traffic and style != "campus" else ()
        self.scene: Scene = build_scene(rng, style, self.path_xy, flat_ground=self.flat_ground, terrain=terrain,
                                        vegetation=vegetation,
                                        terrain_rng=np.random.default_rng([self.seed, 3]),
                                        vegetation_rng=np.random.default_rng([self.seed, 4]), junctions=junctions)

    @property
    def options(self) -> WorldOptions:
        """The opt-in options this world was built with."""
        return {"traffic": self.traffic, "terrain": self.terrain, "vegetation": self.vegetation,
                "vibration": self.vibration}

    @staticmethod
    def length_for_frames(frames: int, rate_hz: float = 10.0, speed: float | None = None) -> float:
        """Road length (m) that fits a drive of ``frames`` scans at top speed (or at ``speed``), plus the end
        margins."""
        top = _MAX_SPEED if speed is None else max(float(speed), _MAX_SPEED)
        return float(np.ceil((frames - 1) / rate_hz * top + 2.0 * _END_MARGIN_M + 10.0))

    def trajectory(self, frames: int, rng: np.random.Generator, rate_hz: float = 10.0,
                   speed: float | None = None, motion: str = "vehicle") -> tuple[np.ndarray, np.ndarray]:
        """The sensor's motion along the road: poses (N, 4, 4) T_world_lidar and times_ns (N,) int64 from 0.

        ``motion='vehicle'``: a drive, speed 5-15 m/s varying smoothly, or a constant ``speed`` [m/s] (a fast
        vehicle: 15 m/s is the motion distortion benchmark's); right lane, ground-following pitch/roll
        (:func:`.trajectory.vehicle_trajectory`). The same number of random draws either way, so the drive's other
        choices do not depend on ``speed``. ``motion='handheld'``: a walk at 0.8-1.8 m/s (or ``speed``) with the
        sensor in hand, looking around by up to +-60 deg in fast turns and swaying by up to 8 deg
        (:func:`.trajectory.handheld_trajectory`). With ``vibration`` a vehicle's poses carry body vibration
        (:func:`.trajectory.vibrate`, drawn from ``rng`` after the drive); on rough terrain the sensor sits on the
        body's z axis.
        """
        if motion == "handheld":
            walk = (0.8, 1.8) if speed is None else (float(speed), float(speed))
            return handheld_trajectory(self.path_xy, frames, rng, self.scene.ground.height, rate_hz=rate_hz,
                                       speed_range=walk, end_margin_m=_END_MARGIN_M)
        if motion != "vehicle":
            raise ValueError(f"motion must be 'vehicle' or 'handheld', got {motion!r}")
        speed_range = (5.0, _MAX_SPEED) if speed is None else (float(speed), float(speed))
        poses, times_ns = vehicle_trajectory(self.path_xy, frames, rng, self.scene.ground.height,
                                             self.scene.ground.gradient, rate_hz=rate_hz, speed_range=speed_range,
                                             sensor_height=self.sensor.mount_height, end_margin_m=_END_MARGIN_M,
                                             body_mount=self.terrain == "rough")
        if self.vibration:
            poses = vibrate(poses, times_ns, rng)
        return poses, times_ns

    def traffic_for(self, poses_world: np.ndarray, times_ns: np.ndarray, rng: np.random.Generator,
                    motion: str = "vehicle") -> Traffic:
        """The moving actors of a drive: poses (F, 4, 4) T_world_lidar and times_ns (F,) from :meth:`trajectory`
        (``motion`` as given there). Drawn from ``rng`` alone (:func:`.actors.build_traffic`)."""
        return build_traffic(rng, self.scene, poses_world, times_ns, ego=motion)

    def scan(self, T_world_lidar: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One scan from pose (4, 4) T_world_lidar: xyz (N, 3) float64 sensor frame, intensity (N,) float32."""
        return self.sensor.scan(self.scene, T_world_lidar, rng)

    def scan_timed(self, T_world_lidar: np.ndarray, rng: np.random.Generator,
                   twist: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One sweep from pose (4, 4) T_world_lidar at its start, moving with ``twist`` (6,) during it (None: not
        moving): xyz (N, 3) float64 as measured (module docstring), intensity (N,) float32, firing times (N,)
        float64 s since the start (:meth:`.sensor.SensorModel.scan_timed`)."""
        return self.sensor.scan_timed(self.scene, T_world_lidar, rng, twist)

    def scan_labelled(self, T_world_lidar: np.ndarray, rng: np.random.Generator, traffic: Traffic | None,
                      time_s: float, twist: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`scan_timed` with the moving actors of ``traffic`` at drive time ``time_s`` (the sweep's start):
        xyz (N, 3) float64 sensor frame, intensity (N,) float32, firing times (N,) float64 s, instance (N,) int32
        (0 static, k + 1 for ``traffic.actors[k]``) (:meth:`.sensor.SensorModel.scan_labelled`)."""
        return self.sensor.scan_labelled(self.scene, T_world_lidar, rng, traffic, time_s, twist)

    def metadata(self) -> dict[str, Any]:
        """JSON-able recipe: ``SyntheticWorld(**meta)`` rebuilds this world. Options are listed only where they
        differ from the defaults, so a default world's recipe is what it always was."""
        meta = {"seed": self.seed, "style": self.style, "sensor": dataclasses.asdict(self.sensor),
                "flat_ground": self.flat_ground, "length_m": self.length_m}
        meta.update({k: v for k, v in self.options.items() if v != _DEFAULT_OPTIONS[k]})
        return meta

    @classmethod
    def from_metadata(cls, meta: dict[str, Any]) -> "SyntheticWorld":
        """Rebuild from :meth:`metadata` (or the ``world`` entry of ``synthetic.json``)."""
        sensor = meta["sensor"]
        sensor = SensorModel(**sensor) if isinstance(sensor, dict) else sensor
        options = {k: meta[k] for k in _DEFAULT_OPTIONS if k in meta}
        return cls(meta["seed"], meta["style"], sensor, meta["flat_ground"], meta["length_m"], **options)

    def __getstate__(self) -> dict[str, Any]:
        return self.metadata()

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**{**state, "sensor": SensorModel(**state["sensor"])})


def _junctions(rng: np.random.Generator, length_m: float) -> tuple[float, ...]:
    """Arc lengths of cross streets: every 120-250 m, the first 40-150 m in, none within 30 m of the road's end."""
    out, s = [], rng.uniform(40.0, 150.0)
    while s < length_m - 30.0:
        out.append(float(s))
        s += rng.uniform(120.0, 250.0)
    return tuple(out)


def load_world(seq_dir: str | Path) -> tuple[SyntheticWorld, np.ndarray]:
    """Rebuild the world of a generated sequence: (world, (4, 4) T_world_lidar0).

    World coordinates of a read-back point p of scan i: ``T_world_lidar0 @ poses_lidar[i] @ p``.
    """
    meta = json.loads((Path(seq_dir) / METADATA_FILE).read_text(encoding="utf-8"))
    return SyntheticWorld.from_metadata(meta["world"]), np.array(meta["T_world_lidar0"], dtype=np.float64)


def load_traffic(seq_dir: str | Path, world: SyntheticWorld | None = None) -> Traffic:
    """The moving actors of a generated sequence with traffic (``synthetic.json`` -> ``traffic``), on its world
    (rebuilt with :func:`load_world` unless given). Actor poses are on the drive's clock: scan i's stamp is
    ``KittiSequence(seq_dir).times_ns[i] * 1e-9`` s, and ``T_world_actor`` is in the world frame (scan 0 at
    ``T_world_lidar0``). Raises ValueError for a sequence without traffic."""
    meta = json.loads((Path(seq_dir) / METADATA_FILE).read_text(encoding="utf-8"))
    if "traffic" not in meta:
        raise ValueError(f"{seq_dir} was generated without traffic")
    world = world if world is not None else SyntheticWorld.from_metadata(meta["world"])
    return Traffic.from_json(meta["traffic"], world.path_xy, world.scene.ground)


def point_poses(seq_dir: str | Path, i: int, point_times_ns: np.ndarray) -> np.ndarray:
    """Exact ground truth of a motion-distorted sequence's points: (N, 4, 4) T_lidar0_lidar(tau) of frame ``i``'s
    points fired ``point_times_ns`` (N,) ns after its stamp; ``T @ p`` puts a stored point p in the frame of scan 0.
    Raises ValueError for a sequence generated without motion distortion."""
    meta = json.loads((Path(seq_dir) / METADATA_FILE).read_text(encoding="utf-8"))
    if not meta.get("motion_distortion"):
        raise ValueError(f"{seq_dir} was generated without motion distortion: one pose per scan is exact")
    twist = np.asarray(meta["sweep_twists"][i], dtype=np.float64)
    tau = np.asarray(point_times_ns, dtype=np.float64).reshape(-1, 1) * 1e-9
    R, t = exp_rt(twist[None] * tau)
    out = np.tile(np.eye(4), (len(tau), 1, 1))
    out[:, :3, :3], out[:, :3, 3] = R, t
    return KittiSequence(seq_dir).poses_lidar[i] @ out


def generate_sequence(out_root: str | Path, frames: int = 100, seed: int = 0, sequence: str = "00",
                      sensor: str | SensorModel = "hdl64", style: str = "urban", flat_ground: bool = False,
                      progress: bool = True, length_m: float | None = None, motion_distortion: bool = False,
                      speed: float | None = None, motion: str = "vehicle", *, traffic: bool = False,
                      terrain: Terrain = "gentle", vegetation: Vegetation = "normal",
                      vibration: bool = False) -> Path:
    """Generate a drive and write it as KITTI sequence ``out_root/sequences/<sequence>``; returns that folder.

    Poses are written relative to the first scan (KITTI convention: P_0 = I); ``synthetic.json`` records the
    world recipe and T_world_lidar0. Deterministic: the same arguments give byte-identical files.

    Args:
        frames: number of scans at 10 Hz.
        seed: seeds world, drive and sensor noise.
        length_m: road length; default :meth:`SyntheticWorld.length_for_frames`.
        progress: show a tqdm bar on stderr.
        motion_distortion: record each sweep while the sensor moves (module docstring); adds
            ``point_times/%06d.bin`` and ``motion_distortion``, ``stamp``, ``sweep_twists`` to ``synthetic.json``.
        speed: constant speed [m/s] (0 < speed <= 40) instead of the default smooth 5-15 m/s (walk: 0.8-1.8).
        motion: ``'vehicle'`` (a drive) or ``'handheld'`` (a walk with the sensor in hand, fast turns; with a
            Livox-style sensor the hand-held capture its users make).
        traffic: moving actors (module docstring); adds ``labels/%06d.label`` (:mod:`.labels`) and ``traffic``
            (the drive's actors, :func:`load_traffic`) to ``synthetic.json``.
        terrain, vegetation, vibration: the world's options (:class:`SyntheticWorld`), recorded in
            ``synthetic.json`` -> ``world`` where not the default, so :func:`load_world` rebuilds the same world.
    """
    if speed is not None and not 0.0 < speed <= 40.0:
        raise ValueError(f"speed must be in (0, 40] m/s, got {speed}")
    if length_m is None:
        length_m = SyntheticWorld.length_for_frames(frames, speed=speed)
    world = SyntheticWorld(seed, style=style, sensor=sensor, flat_ground=flat_ground, length_m=length_m,
                           traffic=traffic, terrain=terrain, vegetation=vegetation, vibration=vibration)
    rng = np.random.default_rng([int(seed), 1])  # drive + sensor stream
    poses_world, times_ns = world.trajectory(frames, rng, speed=speed, motion=motion)
    T_world_lidar0 = poses_world[0]
    poses_rel = invert(T_world_lidar0) @ poses_world
    poses_rel[0] = np.eye(4)  # exactly, not to round-off
    twists = sweep_twists(poses_world, times_ns) if motion_distortion else None
    actors = world.traffic_for(poses_world, times_ns, np.random.default_rng([int(seed), 2]), motion) \
        if world.traffic else None
    labels_dir = Path(out_root) / "sequences" / sequence / LABELS_DIR
    if labels_dir.is_dir():  # labels of an earlier sequence written here belong to other scans
        for stale in labels_dir.glob("*.label"):
            stale.unlink()

    def scans() -> Iterator[tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]]:
        for i, T in enumerate(tqdm(poses_world, desc=f"synth {sequence}", unit="scan", disable=not progress)):
            twist = None if twists is None else twists[i]
            if actors is not None:
                xyz, intensity, tau, instance = world.scan_labelled(T, rng, actors, times_ns[i] * 1e-9, twist)
                write_labels(labels_dir.parent, i, instance)
            elif twist is None:
                xyz, intensity = world.scan(T, rng)
            else:
                xyz, intensity, tau = world.scan_timed(T, rng, twist)
            yield (xyz, intensity) if twist is None else (xyz, intensity, np.round(tau * 1e9).astype(np.uint32))

    seq_dir = write_kitti_sequence(out_root, sequence, scans(), poses_rel, times_ns=times_ns)
    if labels_dir.is_dir() and not any(labels_dir.iterdir()):
        labels_dir.rmdir()
    meta = {"generator": "hd2reg_ros.data.synthetic", "frames": int(frames), "world": world.metadata(),
            "T_world_lidar0": T_world_lidar0.tolist()}
    if actors is not None:
        meta["traffic"] = actors.to_json()
    if speed is not None:
        meta["speed_mps"] = float(speed)
    if motion != "vehicle":
        meta["motion"] = motion
    if twists is not None:
        meta.update({"motion_distortion": True, "stamp": "sweep start", "sweep_twists": twists.tolist()})
    (seq_dir / METADATA_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    return seq_dir


@dataclass(frozen=True)
class DynamicPair:
    """Two scans of a drive with moving actors and their ground truth (:func:`dynamic_pair`).

    source: (N, 3) float64 in the source sensor frame; target: (M, 3) float64 in the target sensor frame;
    T_target_source: (4, 4) exact relative pose (``x_target = T_target_source @ x_source`` for static points);
    source_labels (N,), target_labels (M,): uint8, 0 static, 1 moving actor; source_instances (N,),
    target_instances (M,): int32 actor instance ids (0 static, k + 1 for ``traffic.actors[k]``); traffic: the
    actors; times_s: (2,) drive times of the two scans; T_world_source, T_world_target: (4, 4) the scans' poses.
    """

    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    source_labels: np.ndarray
    target_labels: np.ndarray
    source_instances: np.ndarray
    target_instances: np.ndarray
    traffic: Traffic
    times_s: np.ndarray
    T_world_source: np.ndarray
    T_world_target: np.ndarray


def dynamic_pair(seed: int = 0, sensor: str | SensorModel = "vlp16", style: str = "urban", frames_apart: int = 5,
                 speed: float | None = None, terrain: Terrain = "gentle", vegetation: Vegetation = "normal",
                 vibration: bool = False, min_actor_points: int = 30, world: SyntheticWorld | None = None
                 ) -> DynamicPair:
    """A small registration pair in a world with traffic: scans 0 and ``frames_apart`` of a drive (10 Hz, no
    motion distortion), with a moving vehicle seen by both (the lead car or another, >= ``min_actor_points``
    points in each; on ``'campus'``, which has no cars, any actor). Deterministic in its arguments.

    world: reuse a world built with traffic (its seed, style, sensor and options then rule; the drive is still
    drawn from ``seed``). Tries up to 8 drives for one that shows a vehicle in both scans; RuntimeError if none.
    """
    if world is None:
        world = SyntheticWorld(seed, style=style, sensor=sensor, length_m=SyntheticWorld.length_for_frames(
            frames_apart + 1, speed=speed), traffic=True, terrain=terrain, vegetation=vegetation, vibration=vibration)
    kinds = VEHICLES if world.style != "campus" else None
    rng = np.random.default_rng([int(seed), 5])
    for _ in range(8):
        poses, times_ns = world.trajectory(frames_apart + 1, rng, speed=speed)
        traffic = world.traffic_for(poses, times_ns, rng)
        src = world.scan_labelled(poses[0], rng, traffic, 0.0)
        tgt = world.scan_labelled(poses[-1], rng, traffic, times_ns[-1] * 1e-9)
        seen = [np.bincount(scan[3], minlength=len(traffic) + 1)[1:] for scan in (src, tgt)]
        both = (seen[0] >= min_actor_points) & (seen[1] >= min_actor_points)
        if kinds is not None:
            both &= np.array([a.kind in kinds for a in traffic.actors], dtype=bool)
        if both.any():
            return DynamicPair(source=src[0], target=tgt[0], T_target_source=invert(poses[-1]) @ poses[0],
                               source_labels=(src[3] > 0).astype(np.uint8),
                               target_labels=(tgt[3] > 0).astype(np.uint8),
                               source_instances=src[3], target_instances=tgt[3], traffic=traffic,
                               times_s=np.array([0.0, times_ns[-1] * 1e-9]), T_world_source=poses[0],
                               T_world_target=poses[-1])
    raise RuntimeError(f"no drive of seed {seed} shows a moving vehicle in both scans")
