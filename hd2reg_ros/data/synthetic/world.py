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
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from tqdm import tqdm

from ...geometry.se3 import invert
from ...geometry.twist import exp_rt, sweep_twists
from ..kitti import KittiSequence, write_kitti_sequence
from .scene import Scene, build_scene
from .sensor import SensorModel, get_sensor
from .trajectory import handheld_trajectory, road_centreline, vehicle_trajectory

METADATA_FILE = "synthetic.json"
"""Written beside calib.txt by :func:`generate_sequence`."""

_END_MARGIN_M = 40.0  # drives stay this far from the road ends, so the first and last scans see a full scene
_MAX_SPEED = 15.0


class SyntheticWorld:
    """A static ray-cast world along a random road.

    Args:
        seed: seeds the road and the scene (nothing else); same arguments -> the same world.
        style: one of ``scene.STYLES`` (see :mod:`.scene`).
        sensor: preset name (``'hdl64'``, ``'vlp32'``, ``'vlp16'``) or a :class:`SensorModel`.
        flat_ground: the plane z = 0 instead of rolling terrain.
        length_m: road length; a drive of F frames at 10 Hz needs ``length_for_frames(F)``.

    A world pickles as its recipe and rebuilds on load (the ray caster itself cannot be pickled), so it can be
    handed to data-loader worker processes.
    """

    def __init__(self, seed: int, style: str = "urban", sensor: str | SensorModel = "hdl64",
                 flat_ground: bool = False, length_m: float = 500.0) -> None:
        self.seed = int(seed)
        self.style = style
        self.sensor = get_sensor(sensor)
        self.flat_ground = bool(flat_ground)
        self.length_m = float(length_m)
        rng = np.random.default_rng([self.seed, 0])  # world stream, apart from the drives' streams
        self.path_xy: np.ndarray = road_centreline(rng, self.length_m)
        self.scene: Scene = build_scene(rng, style, self.path_xy, flat_ground=self.flat_ground)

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
        (:func:`.trajectory.handheld_trajectory`).
        """
        if motion == "handheld":
            walk = (0.8, 1.8) if speed is None else (float(speed), float(speed))
            return handheld_trajectory(self.path_xy, frames, rng, self.scene.ground.height, rate_hz=rate_hz,
                                       speed_range=walk, end_margin_m=_END_MARGIN_M)
        if motion != "vehicle":
            raise ValueError(f"motion must be 'vehicle' or 'handheld', got {motion!r}")
        speed_range = (5.0, _MAX_SPEED) if speed is None else (float(speed), float(speed))
        return vehicle_trajectory(self.path_xy, frames, rng, self.scene.ground.height, self.scene.ground.gradient,
                                  rate_hz=rate_hz, speed_range=speed_range,
                                  sensor_height=self.sensor.mount_height, end_margin_m=_END_MARGIN_M)

    def scan(self, T_world_lidar: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One scan from pose (4, 4) T_world_lidar: xyz (N, 3) float64 sensor frame, intensity (N,) float32."""
        return self.sensor.scan(self.scene, T_world_lidar, rng)

    def scan_timed(self, T_world_lidar: np.ndarray, rng: np.random.Generator,
                   twist: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One sweep from pose (4, 4) T_world_lidar at its start, moving with ``twist`` (6,) during it (None: not
        moving): xyz (N, 3) float64 as measured (module docstring), intensity (N,) float32, firing times (N,)
        float64 s since the start (:meth:`.sensor.SensorModel.scan_timed`)."""
        return self.sensor.scan_timed(self.scene, T_world_lidar, rng, twist)

    def metadata(self) -> dict[str, Any]:
        """JSON-able recipe: ``SyntheticWorld(**meta)`` rebuilds this world."""
        return {"seed": self.seed, "style": self.style, "sensor": dataclasses.asdict(self.sensor),
                "flat_ground": self.flat_ground, "length_m": self.length_m}

    @classmethod
    def from_metadata(cls, meta: dict[str, Any]) -> "SyntheticWorld":
        """Rebuild from :meth:`metadata` (or the ``world`` entry of ``synthetic.json``)."""
        sensor = meta["sensor"]
        sensor = SensorModel(**sensor) if isinstance(sensor, dict) else sensor
        return cls(meta["seed"], meta["style"], sensor, meta["flat_ground"], meta["length_m"])

    def __getstate__(self) -> dict[str, Any]:
        return self.metadata()

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**{**state, "sensor": SensorModel(**state["sensor"])})


def load_world(seq_dir: str | Path) -> tuple[SyntheticWorld, np.ndarray]:
    """Rebuild the world of a generated sequence: (world, (4, 4) T_world_lidar0).

    World coordinates of a read-back point p of scan i: ``T_world_lidar0 @ poses_lidar[i] @ p``.
    """
    meta = json.loads((Path(seq_dir) / METADATA_FILE).read_text(encoding="utf-8"))
    return SyntheticWorld.from_metadata(meta["world"]), np.array(meta["T_world_lidar0"], dtype=np.float64)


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
                      speed: float | None = None, motion: str = "vehicle") -> Path:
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
    """
    if speed is not None and not 0.0 < speed <= 40.0:
        raise ValueError(f"speed must be in (0, 40] m/s, got {speed}")
    if length_m is None:
        length_m = SyntheticWorld.length_for_frames(frames, speed=speed)
    world = SyntheticWorld(seed, style=style, sensor=sensor, flat_ground=flat_ground, length_m=length_m)
    rng = np.random.default_rng([int(seed), 1])  # drive + sensor stream
    poses_world, times_ns = world.trajectory(frames, rng, speed=speed, motion=motion)
    T_world_lidar0 = poses_world[0]
    poses_rel = invert(T_world_lidar0) @ poses_world
    poses_rel[0] = np.eye(4)  # exactly, not to round-off
    twists = sweep_twists(poses_world, times_ns) if motion_distortion else None

    def scans() -> Iterator[tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]]:
        for i, T in enumerate(tqdm(poses_world, desc=f"synth {sequence}", unit="scan", disable=not progress)):
            if twists is None:
                yield world.scan(T, rng)
            else:
                xyz, intensity, tau = world.scan_timed(T, rng, twists[i])
                yield xyz, intensity, np.round(tau * 1e9).astype(np.uint32)

    seq_dir = write_kitti_sequence(out_root, sequence, scans(), poses_rel, times_ns=times_ns)
    meta = {"generator": "hd2reg_ros.data.synthetic", "frames": int(frames), "world": world.metadata(),
            "T_world_lidar0": T_world_lidar0.tolist()}
    if speed is not None:
        meta["speed_mps"] = float(speed)
    if motion != "vehicle":
        meta["motion"] = motion
    if twists is not None:
        meta.update({"motion_distortion": True, "stamp": "sweep start", "sweep_twists": twists.tolist()})
    (seq_dir / METADATA_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    return seq_dir
