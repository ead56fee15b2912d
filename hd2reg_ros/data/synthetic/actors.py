"""Moving actors of the synthetic world: cars, vans, pedestrians and cyclists, each on its own smooth trajectory,
ray cast together with the static scene at the time each ray fires.

World frame: x, y horizontal, z up. An actor's body frame: x forward (its direction of travel), y left, z up,
origin on the ground under the centre of its footprint. Time t: seconds on the drive's clock (0 at the drive's
first stamp, ``times_ns * 1e-9``).

Trajectories. An actor moves along a path, either the road centreline offset by a constant ``lateral`` (lanes,
sidewalks, the shoulder) or a straight ``segment`` across the road (crossing traffic). Its arc length on the path
is a :class:`Motion` s(t), monotone, so it never reverses; position and heading follow from the path, height from
the ground (+ ``lift`` on a raised sidewalk), and vehicles pitch and roll with the ground's slope. An actor exists
while s(t) lies on its path: cars leave at the ends of the road, crossing traffic appears and vanishes at the ends
of its segment (a side street or driveway behind the corridor's clear stretch, the sidewalks for pedestrians).

Who is where (:func:`build_traffic`, drawn for one drive, because a lead car and safe crossings need the drive):
- a lead car in the ego lane 12-25 m ahead at the ego's speed (the gap breathing by up to 3 m), and with
  probability 1/2 a follower 10-20 m behind (vehicle drives on roads; not in ``'campus'``, not for a walker);
- oncoming cars and vans in the other lane, a platoon at a common 8-14 m/s, each surging by up to 1.5 m;
- crossing cars at junction-like spots: where a corridor across the road is clear of static structure for at
  least 3 m beyond both sidewalks (a gap between buildings, a field entrance), timed to cross before or after
  the ego passes; crossing pedestrians at crosswalks;
- pedestrians and cyclists on the sidewalks (on the verge and the shoulder of a country road, on and beside a
  campus path), both directions, 0.9-1.7 m/s and 3-6 m/s.
No actor overlaps the ego or another actor at any time of the drive (oriented footprints, tested every 50 ms),
and walkers, cyclists and crossing traffic keep clear of the static scene; candidates that fail are dropped.

Ray casting (:meth:`Traffic.cast`). The static scene keeps its own RaycastingScene; the actors near the sensor
are placed at a time and put in a small second one, and each ray takes the nearer of its two hits. Without
motion distortion every ray sees the actors at the scan's stamp; with it the sweep is cut into ``slices`` (16)
time slices by firing time, and a slice's rays see the actors at the slice's mid time, so an actor is off by at
most v * period / (2 * slices) from its pose at a ray's exact firing time (3 cm for 10 m/s at 10 Hz).

Labels. Every return carries its actor's instance id: 0 for the static scene, ``k + 1`` for ``traffic.actors[k]``
(every actor moves, so "moving" = instance > 0). :mod:`.labels` writes them per scan, beside ``velodyne/``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import open3d as o3d
from scipy.interpolate import PchipInterpolator
from scipy.spatial.transform import Rotation

from .scene import _template  # the unit box / cylinder / sphere meshes the static scene is made of
from .trajectory import Polyline

if TYPE_CHECKING:
    from .scene import Ground, Scene

ACTOR_KINDS = ("car", "van", "pedestrian", "cyclist")
VEHICLES = ("car", "van")
LANE_OFFSET = 1.75
"""Lane centres sit this far either side of the centreline (the ego drives at -1.75 m, the right lane)."""

_GRID_S = 0.05  # time step of the overlap checks
_MARGIN = 0.25  # metres kept between any two footprints


@dataclass(frozen=True)
class Motion:
    """Arc length s(t) [m] on an actor's path at drive time t [s].

    A wave ``s0 + v t + a sin(w t + phi)`` with ``|a w| < |v|`` (monotone), or, when ``knots_t`` is given, the
    monotone pchip through (knots_t, knots_s), continued beyond the last knot at its end speed (the lead car and
    the follower, whose s follows the ego's drive frame by frame).
    """

    s0: float = 0.0
    v: float = 0.0
    a: float = 0.0
    w: float = 0.0
    phi: float = 0.0
    knots_t: tuple[float, ...] = ()
    knots_s: tuple[float, ...] = ()

    @cached_property
    def _spline(self) -> PchipInterpolator:
        return PchipInterpolator(np.asarray(self.knots_t), np.asarray(self.knots_s), extrapolate=False)

    def at(self, t: np.ndarray) -> np.ndarray:
        """(N,) times -> (N,) float64 arc lengths."""
        t = np.asarray(t, dtype=np.float64)
        if not self.knots_t:
            return self.s0 + self.v * t + self.a * np.sin(self.w * t + self.phi)
        kt, ks = self.knots_t, self.knots_s
        t_end = np.clip(t, kt[0], kt[-1])
        spline = self._spline
        rate = spline.derivative()(np.array([kt[0], kt[-1]]))
        s = spline(t_end)
        return s + np.where(t > kt[-1], (t - kt[-1]) * rate[1], 0.0) + np.where(t < kt[0], (t - kt[0]) * rate[0], 0.0)

    @property
    def backwards(self) -> bool:
        """True when s decreases with time (the actor travels against its path's direction)."""
        if self.knots_t:
            return self.knots_s[-1] < self.knots_s[0]
        return self.v < 0.0


@dataclass(frozen=True)
class Actor:
    """One moving object (module docstring).

    kind: one of ``ACTOR_KINDS``; length, width, height: its footprint (along x, y) and height in metres;
    reflectance: of its body (its mesh derives the parts' from it); motion: s(t) on its path; lateral: the path's
    offset from the road centreline (left positive) when ``segment`` is None, else unused; segment: a straight
    path (x0, y0, x1, y1) in world xy, s measured from its start; lift: height of its feet or wheels above the
    ground (a raised sidewalk's kerb height).
    """

    kind: str
    length: float
    width: float
    height: float
    reflectance: float
    motion: Motion
    lateral: float = 0.0
    segment: tuple[float, float, float, float] | None = None
    lift: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ACTOR_KINDS:
            raise ValueError(f"actor kind must be one of {ACTOR_KINDS}, got {self.kind!r}")

    @property
    def radius(self) -> float:
        """Half the footprint's diagonal: no part of the actor is farther from its origin in xy."""
        return 0.5 * float(np.hypot(self.length, self.width))


@dataclass(frozen=True)
class ActorHits:
    """Per ray: t_hit (M,) float32 (inf: no actor hit), normals (M, 3) float32 world frame, reflectance (M,)
    float32, instance (M,) int32 (``k + 1`` for ``traffic.actors[k]``, 0: no hit)."""

    t_hit: np.ndarray
    normals: np.ndarray
    reflectance: np.ndarray
    instance: np.ndarray


class Traffic:
    """The actors of one drive, posed at any time and ray cast against (module docstring).

    Args:
        actors: the actors; instance id k + 1 is ``actors[k]``.
        path_xy: (M, 2) road centreline of the world (lateral paths are offsets of it).
        ground: the world's ground (``scene.ground``).
    """

    def __init__(self, actors: Sequence[Actor], path_xy: np.ndarray, ground: Ground) -> None:
        self.actors: tuple[Actor, ...] = tuple(actors)
        if len(self.actors) >= 2**16:
            raise ValueError("at most 65535 actors (instance ids are 16-bit in the label files)")
        self.road = Polyline(path_xy)
        self.ground = ground
        K = len(self.actors)
        self._wave = np.array([not a.motion.knots_t for a in self.actors], dtype=bool)
        self._wave_params = np.array([[a.motion.s0, a.motion.v, a.motion.a, a.motion.w, a.motion.phi]
                                      for a in self.actors]).reshape(K, 5)
        self._on_road = np.array([a.segment is None for a in self.actors], dtype=bool)
        self._lateral = np.array([a.lateral for a in self.actors])
        seg = np.array([a.segment if a.segment is not None else (0.0, 0.0, 1.0, 0.0) for a in self.actors])
        seg = seg.reshape(K, 4)
        self._seg_start = seg[:, :2]
        direction = seg[:, 2:] - seg[:, :2]
        self._seg_length = np.linalg.norm(direction, axis=1)
        self._seg_dir = direction / np.maximum(self._seg_length, 1e-9)[:, None]
        self._extent = np.where(self._on_road, self.road.length, self._seg_length)
        self._backwards = np.array([a.motion.backwards for a in self.actors], dtype=bool)
        self._vehicle = np.array([a.kind in VEHICLES for a in self.actors], dtype=bool)
        self._lift = np.array([a.lift for a in self.actors])
        self._radius = np.array([a.radius for a in self.actors])
        self._half = np.array([[0.5 * a.length, 0.5 * a.width] for a in self.actors]).reshape(K, 2)
        parts = [actor_mesh(a) for a in self.actors]
        self._vertices = np.concatenate([v for v, _, _ in parts]) if parts else np.zeros((0, 3))
        self._vertex_actor = np.concatenate([np.full(len(v), k) for k, (v, _, _) in enumerate(parts)]) \
            if parts else np.zeros(0, dtype=np.int64)
        base = np.cumsum([0] + [len(v) for v, _, _ in parts])
        self._triangles = np.concatenate([t + base[k] for k, (_, t, _) in enumerate(parts)]) \
            if parts else np.zeros((0, 3), dtype=np.int64)
        self._triangle_actor = np.concatenate([np.full(len(t), k) for k, (_, t, _) in enumerate(parts)]) \
            if parts else np.zeros(0, dtype=np.int64)
        self._reflectance = np.concatenate([r for _, _, r in parts]).astype(np.float32) if parts \
            else np.zeros(0, dtype=np.float32)

    def __len__(self) -> int:
        return len(self.actors)

    # ------------------------------------------------------------------------------------------ poses

    def planar(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Footprints at (S,) times: xy (S, K, 2) world, yaw (S, K) of the body x axis, active (S, K) bool."""
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        S, K = len(t), len(self.actors)
        s = np.empty((S, K))
        s0, v, a, w, phi = self._wave_params[self._wave].T
        s[:, self._wave] = s0 + v * t[:, None] + a * np.sin(w * t[:, None] + phi)
        for k in np.flatnonzero(~self._wave):
            s[:, k] = self.actors[k].motion.at(t)
        xy = np.empty((S, K, 2))
        yaw = np.empty((S, K))
        road = self._on_road
        if road.any():
            s_road = s[:, road]
            xy[:, road] = self.road.offset(s_road.ravel(), np.broadcast_to(self._lateral[road], s_road.shape).ravel()
                                           ).reshape(S, -1, 2)
            yaw[:, road] = self.road.heading(s_road)
        seg = ~road
        if seg.any():
            xy[:, seg] = self._seg_start[seg] + s[:, seg, None] * self._seg_dir[seg]
            yaw[:, seg] = np.arctan2(self._seg_dir[seg, 1], self._seg_dir[seg, 0])
        yaw = yaw + np.where(self._backwards, np.pi, 0.0)
        active = (s >= 0.0) & (s <= self._extent)
        return xy, yaw, active

    def poses(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Poses at (S,) times: T_world_actor (S, K, 4, 4) float64 and active (S, K) bool.

        Height: the ground (+ lift); vehicles pitch and roll with the ground's slope, walkers and cyclists stay
        upright."""
        xy, yaw, active = self.planar(times)
        S, K = yaw.shape
        flat_xy = xy.reshape(-1, 2)
        z = self.ground.height(flat_xy).reshape(S, K) + self._lift
        pitch = np.zeros((S, K))
        roll = np.zeros((S, K))
        if self._vehicle.any():
            veh = np.broadcast_to(self._vehicle, (S, K))
            grad = self.ground.gradient(xy[veh])
            c, sn = np.cos(yaw[veh]), np.sin(yaw[veh])
            pitch[veh] = -np.arctan(grad[:, 0] * c + grad[:, 1] * sn)  # as the ego's: nose up on a climb < 0
            roll[veh] = np.arctan(-grad[:, 0] * sn + grad[:, 1] * c)
        T = np.tile(np.eye(4), (S, K, 1, 1))
        if K:
            T[..., :3, :3] = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], -1).reshape(-1, 3)
                                                 ).as_matrix().reshape(S, K, 3, 3)
        T[..., :2, 3] = xy
        T[..., 2, 3] = z
        return T, active

    # ------------------------------------------------------------------------------------------ casting

    def cast(self, rays: np.ndarray, ray_slice: np.ndarray, slice_times: np.ndarray, origin: np.ndarray,
             reach: float) -> ActorHits | None:
        """Ray cast the actors: rays (M, 6) float32 world (origin, unit direction), ray_slice (M,) int slice index
        per ray, slice_times (S,) drive time of each slice; only actors within ``reach`` metres (xy) of
        ``origin`` (3,) at the first slice's time are cast. None when no actor is that near."""
        rays = np.asarray(rays, dtype=np.float32)
        slice_times = np.asarray(slice_times, dtype=np.float64).reshape(-1)
        if not self.actors:
            return None
        xy, _, active = self.planar(slice_times[:1])
        near = active[0] & (np.linalg.norm(xy[0] - np.asarray(origin)[:2], axis=1) <= reach + self._radius + 5.0)
        if not near.any():
            return None
        chosen = np.flatnonzero(near)
        keep_vertex = near[self._vertex_actor]
        new_index = np.cumsum(keep_vertex) - 1
        local = self._vertices[keep_vertex]
        local_actor = np.searchsorted(chosen, self._vertex_actor[keep_vertex])
        keep_triangle = near[self._triangle_actor]
        triangles = np.ascontiguousarray(new_index[self._triangles[keep_triangle]], dtype=np.uint32)
        triangle_actor = self._triangle_actor[keep_triangle]
        reflectance = self._reflectance[keep_triangle]
        triangles_tensor = o3d.core.Tensor(triangles)

        M = len(rays)
        t_hit = np.full(M, np.inf, dtype=np.float32)
        normals = np.zeros((M, 3), dtype=np.float32)
        refl = np.zeros(M, dtype=np.float32)
        instance = np.zeros(M, dtype=np.int32)
        T, _ = self.poses(slice_times)
        T = T[:, chosen]
        order = np.argsort(ray_slice, kind="stable")
        bounds = np.searchsorted(ray_slice[order], np.arange(len(slice_times) + 1))
        for k in range(len(slice_times)):
            idx = order[bounds[k]:bounds[k + 1]]
            if not len(idx):
                continue
            R, t = T[k, :, :3, :3], T[k, :, :3, 3]
            world = np.einsum("nij,nj->ni", R[local_actor], local) + t[local_actor]
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(world.astype(np.float32)), triangles_tensor)
            hits = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays[idx])))
            th = hits["t_hit"].numpy()
            hit = np.isfinite(th)
            idx, prim = idx[hit], hits["primitive_ids"].numpy()[hit].astype(np.int64)
            t_hit[idx] = th[hit]
            normals[idx] = hits["primitive_normals"].numpy()[hit]
            refl[idx] = reflectance[prim]
            instance[idx] = triangle_actor[prim] + 1
        return ActorHits(t_hit, normals, refl, instance)

    # ------------------------------------------------------------------------------------------ JSON

    def to_json(self) -> list[dict[str, Any]]:
        """The actors as JSON-able dicts (exact: floats round-trip); :meth:`from_json` rebuilds them."""
        out = []
        for a in self.actors:
            d = dataclasses.asdict(a)
            d["motion"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in d["motion"].items()
                           if v != getattr(Motion(), k)}
            if a.segment is None:
                del d["segment"]
            else:
                d["segment"] = list(a.segment)
            out.append(d)
        return out

    @classmethod
    def from_json(cls, data: Sequence[dict[str, Any]], path_xy: np.ndarray, ground: Ground) -> "Traffic":
        """Rebuild from :meth:`to_json` and the world's (M, 2) centreline and ground."""
        actors = []
        for d in data:
            m = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d["motion"].items()}
            seg = d.get("segment")
            actors.append(Actor(**{**d, "motion": Motion(**m), "segment": None if seg is None else tuple(seg)}))
        return cls(actors, path_xy, ground)


# ---------------------------------------------------------------------------------------------- meshes


def _part(kind: str, scale: tuple[float, float, float], centre: tuple[float, float, float],
          axis_y: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A unit template scaled, optionally turned to lie along y (wheels), centred at ``centre`` (body frame)."""
    v, t = _template(kind)
    v = v * np.asarray(scale)
    if kind != "sphere":
        v = v - [0.0, 0.0, 0.5 * scale[2]]  # templates stand on z = 0: centre them
    if axis_y:
        v = v @ np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]).T  # z -> y
    return v + np.asarray(centre), t


def actor_mesh(actor: Actor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The actor's mesh in its body frame: vertices (V, 3) float64, triangles (T, 3) int64, reflectance (T,)
    float32. Deterministic in the actor's fields (no randomness: a saved traffic rebuilds the same meshes)."""
    L, W, H, r = actor.length, actor.width, actor.height, actor.reflectance
    parts: list[tuple[str, tuple, tuple, bool, float]] = []  # (template, scale, centre, along y, reflectance)
    if actor.kind in VEHICLES:
        wheel = 0.32 if actor.kind == "car" else 0.38
        floor = wheel + 0.02
        if actor.kind == "car":
            body_top = floor + 0.8
            parts.append(("box", (L, W, body_top - floor), (0.0, 0.0, 0.5 * (floor + body_top)), False, r))
            # Cabin sunk 5 cm into the body (no coplanar faces), set back, darker (glass).
            cabin = (0.55 * L, W - 0.1, H - body_top + 0.05)
            parts.append(("box", cabin, (-0.08 * L, 0.0, body_top - 0.05 + 0.5 * cabin[2]), False, 0.15))
        else:
            parts.append(("box", (L, W, H - floor), (0.0, 0.0, 0.5 * (floor + H)), False, r))
        for x in (0.5 * L - 0.85, -0.5 * L + 0.85):
            for y in (0.5 * W - 0.14, -0.5 * W + 0.14):
                parts.append(("cylinder", (wheel, wheel, 0.24), (x, y, wheel), True, 0.05))
    elif actor.kind == "pedestrian":
        leg = 0.47 * H
        for x, y in ((0.08, 0.09), (-0.08, -0.09)):  # mid stride
            parts.append(("box", (0.14, 0.14, leg), (x, y, 0.5 * leg), False, 0.8 * r))
        torso = 0.33 * H
        parts.append(("box", (0.24, 0.4, torso), (0.0, 0.0, leg + 0.5 * torso), False, r))
        for y in (0.25, -0.25):
            parts.append(("box", (0.1, 0.1, 0.32 * H), (0.0, y, leg + torso - 0.16 * H), False, r))
        head = 0.065 * H
        parts.append(("sphere", (head, head, 1.15 * head), (0.0, 0.0, H - 1.15 * head), False, 0.4))
    else:  # cyclist: bicycle plus rider
        wheel = 0.34
        for x in (0.52, -0.52):
            parts.append(("cylinder", (wheel, wheel, 0.05), (x, 0.0, wheel), True, 0.1))
        parts.append(("box", (1.0, 0.05, 0.06), (0.0, 0.0, 0.62), False, 0.6))  # frame
        parts.append(("box", (0.06, 0.05, 0.45), (-0.15, 0.0, 0.6), False, 0.6))  # seat tube
        parts.append(("box", (0.08, 0.5, 0.05), (0.45, 0.0, 1.05), False, 0.6))  # handlebar
        for y in (0.13, -0.13):
            parts.append(("box", (0.12, 0.12, 0.55), (-0.05, y, 0.55), False, 0.8 * r))  # legs
        parts.append(("box", (0.45, 0.38, 0.5), (0.0, 0.0, 1.12), False, r))  # leaning torso
        parts.append(("sphere", (0.11, 0.11, 0.13), (0.12, 0.0, H - 0.13), False, 0.4))
    vertices, triangles, reflectance, base = [], [], [], 0
    for kind, scale, centre, along_y, refl in parts:
        v, t = _part(kind, scale, centre, along_y)
        vertices.append(v)
        triangles.append(t + base)
        reflectance.append(np.full(len(t), refl, dtype=np.float32))
        base += len(v)
    return np.concatenate(vertices), np.concatenate(triangles), np.concatenate(reflectance)


# ---------------------------------------------------------------------------------------------- traffic


def _boxes_overlap(c1: np.ndarray, yaw1: np.ndarray, h1: np.ndarray, c2: np.ndarray, yaw2: np.ndarray,
                   h2: np.ndarray) -> np.ndarray:
    """Whether oriented rectangles overlap (separating axes): centres (..., 2), yaws (...), half sizes (..., 2)
    (along the body's x, y), broadcast against each other -> (...) bool."""
    u1 = np.stack([np.cos(yaw1), np.sin(yaw1)], -1)
    u2 = np.stack([np.cos(yaw2), np.sin(yaw2)], -1)
    axes1 = (u1, np.stack([-u1[..., 1], u1[..., 0]], -1))
    axes2 = (u2, np.stack([-u2[..., 1], u2[..., 0]], -1))
    d = c2 - c1
    separated = np.zeros(np.broadcast_shapes(d.shape[:-1], np.shape(yaw1), np.shape(yaw2)), dtype=bool)
    for axis in (*axes1, *axes2):
        extent1 = sum(h1[..., i] * np.abs((axis * axes1[i]).sum(-1)) for i in range(2))
        extent2 = sum(h2[..., i] * np.abs((axis * axes2[i]).sum(-1)) for i in range(2))
        separated |= np.abs((d * axis).sum(-1)) > extent1 + extent2
    return ~separated


@dataclass
class _Candidates:
    """Actors proposed for a drive, in priority order, with what each must keep clear of."""

    actors: list[Actor] = dataclasses.field(default_factory=list)
    clearance: list[tuple[float, float] | None] = dataclasses.field(default_factory=list)  # (height, metres)

    def add(self, actor: Actor, clearance: tuple[float, float] | None = None) -> None:
        self.actors.append(actor)
        self.clearance.append(clearance)


def _vehicle(rng: np.random.Generator, motion: Motion, lateral: float = 0.0,
             segment: tuple[float, float, float, float] | None = None, van_prob: float = 0.0) -> Actor:
    if rng.random() < van_prob:
        return Actor("van", rng.uniform(5.0, 6.5), rng.uniform(1.95, 2.2), rng.uniform(2.1, 2.7),
                     rng.uniform(0.2, 0.9), motion, lateral, segment)
    return Actor("car", rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.6), rng.uniform(0.1, 0.9),
                 motion, lateral, segment)


def _walker(rng: np.random.Generator, motion: Motion, lateral: float = 0.0,
            segment: tuple[float, float, float, float] | None = None, lift: float = 0.0) -> Actor:
    return Actor("pedestrian", 0.5, 0.6, rng.uniform(1.55, 1.9), rng.uniform(0.1, 0.6), motion, lateral, segment, lift)


def _cyclist(rng: np.random.Generator, motion: Motion, lateral: float, lift: float = 0.0) -> Actor:
    return Actor("cyclist", 1.8, 0.6, rng.uniform(1.65, 1.85), rng.uniform(0.2, 0.7), motion, lateral, None, lift)


def _corridor(scene: Scene, road: Polyline, s: float, height: float, clearance: float,
              reach: float = 40.0) -> tuple[float, float] | None:
    """The clear stretch of a straight line across the road at arc length s: (right, left) extents in metres from
    the centreline within which points ``height`` above the ground keep ``clearance`` from the static scene, or
    None when the road itself is blocked there."""
    q = np.arange(-reach, reach + 0.25, 0.5)
    centre = road.position(np.array([s]))[0]
    h = float(road.heading(np.array([s]))[0])
    xy = centre + q[:, None] * np.array([-np.sin(h), np.cos(h)])
    pts = np.column_stack([xy, scene.ground.height(xy) + height])
    clear = scene.distance(pts) >= clearance
    mid = len(q) // 2
    if not clear[mid]:
        return None
    lo = mid
    while lo > 0 and clear[lo - 1]:
        lo -= 1
    hi = mid
    while hi < len(q) - 1 and clear[hi + 1]:
        hi += 1
    return -float(q[lo]), float(q[hi])


def build_traffic(rng: np.random.Generator, scene: Scene, poses_world: np.ndarray, times_ns: np.ndarray,
                  ego: str = "vehicle", density: float = 1.0) -> Traffic:
    """Draw the traffic of one drive (module docstring) in ``scene`` around the ego poses.

    Args:
        rng: the only source of randomness.
        poses_world: (F, 4, 4) T_world_lidar of the drive; times_ns: (F,) its stamps (the drive clock).
        ego: ``'vehicle'`` (a car's footprint around the sensor, lead car and follower) or ``'handheld'`` (a walker's
            footprint; no car in the walker's lane).
        density: scales the number of walkers, cyclists, oncoming vehicles and junctions.
    """
    if ego not in ("vehicle", "handheld"):
        raise ValueError(f"ego must be 'vehicle' or 'handheld', got {ego!r}")
    road = Polyline(scene.path_xy)
    L = road.length
    hw, edge, kerb = scene.road_half_width, scene.edge, scene.kerb_height
    cars = scene.style != "campus"
    t = np.asarray(times_ns, dtype=np.float64) * 1e-9
    T_end = float(t[-1]) + 0.1  # the last sweep runs a period past its stamp
    ego_xy = poses_world[:, :2, 3]
    s_e, _ = road.project(ego_xy)
    lo, hi = max(0.0, float(s_e.min()) - 150.0), min(L, float(s_e.max()) + 150.0)
    ego_speed = float((s_e[-1] - s_e[0]) / (t[-1] - t[0])) if len(t) > 1 else 10.0
    cand = _Candidates()

    def ego_s(target: float) -> float | None:
        """Drive time at which the ego is at arc length ``target`` (None: not during the drive)."""
        if len(t) < 2 or not s_e.min() <= target <= s_e.max():
            return None
        return float(np.interp(target, s_e, t))

    if cars and ego == "vehicle":
        knots_t = tuple(float(x) for x in t) if len(t) > 1 else (0.0, 1.0)
        base_s = s_e if len(t) > 1 else np.array([s_e[0], s_e[0] + ego_speed])
        kt = np.asarray(knots_t)
        g0 = rng.uniform(12.0, 25.0)
        gap = g0 + _smooth(rng, kt, min(3.0, g0 - 10.0), (6.0, 15.0))
        cand.add(_vehicle(rng, Motion(knots_t=knots_t, knots_s=tuple(float(x) for x in base_s + gap)),
                          -LANE_OFFSET))
        if rng.random() < 0.5:
            g0 = rng.uniform(10.0, 20.0)
            gap = g0 + _smooth(rng, kt, 2.0, (6.0, 15.0))
            cand.add(_vehicle(rng, Motion(knots_t=knots_t, knots_s=tuple(float(x) for x in base_s - gap)),
                              -LANE_OFFSET))
    if cars:  # oncoming platoon: a common speed, so no car catches up with the one ahead
        v = rng.uniform(8.0, 14.0)
        s = hi + v * T_end - rng.uniform(0.0, 30.0)
        while s > lo:
            a = rng.uniform(0.0, 1.5)
            cand.add(_vehicle(rng, Motion(s0=s, v=-v, a=a, w=rng.uniform(0.15, 0.5), phi=rng.uniform(0, 2 * np.pi)),
                              LANE_OFFSET, van_prob=0.15))
            s -= rng.uniform(18.0, 60.0) / density
        # Crossing cars at junction-like spots ahead of (and just behind) the drive.
        span = (max(30.0, float(s_e.min()) - 30.0), min(L - 30.0, float(s_e.max()) + 60.0))
        n = int(np.ceil(max(span[1] - span[0], 0.0) / 120.0 * density))
        for _ in range(4 * n):
            if n == 0 or span[1] <= span[0]:
                break
            sj = rng.uniform(*span)
            extent = _corridor(scene, road, sj, 1.4, 1.15)
            if extent is None or min(extent) < edge + 3.0:
                continue
            n -= 1
            right, left = (min(e, 30.0) for e in extent)
            centre = road.position(np.array([sj]))[0]
            h = float(road.heading(np.array([sj]))[0])
            normal = np.array([-np.sin(h), np.cos(h)])
            for _ in range(1 + int(rng.random() < 0.5)):
                start, end, to_centre = centre - right * normal, centre + left * normal, right
                if rng.random() < 0.5:  # from the left side
                    start, end, to_centre = end, start, left
                v = rng.uniform(4.0, 8.0)
                meet = ego_s(sj - rng.uniform(-30.0, 60.0))
                t_c = meet if meet is not None else rng.uniform(0.0, T_end)
                cand.add(_vehicle(rng, Motion(s0=to_centre - v * t_c, v=v), segment=(*start, *end)), (1.4, 1.15))
    # Crossing pedestrians at crosswalks (sidewalk to sidewalk; on a campus path, strip to strip).
    half = edge - 0.3 if cars else edge + 1.5
    span = (max(10.0, float(s_e.min()) - 20.0), min(L - 10.0, float(s_e.max()) + 50.0))
    n = int(np.ceil(max(span[1] - span[0], 0.0) / (80.0 if scene.style in ("urban", "campus") else 200.0)
                    * density))
    for _ in range(n):
        sc = rng.uniform(*span)
        centre = road.position(np.array([sc]))[0]
        h = float(road.heading(np.array([sc]))[0])
        normal = np.array([-np.sin(h), np.cos(h)])
        start, end = centre - half * normal, centre + half * normal
        if rng.random() < 0.5:
            start, end = end, start
        v = rng.uniform(1.0, 1.6)
        meet = ego_s(sc - rng.uniform(-20.0, 50.0))
        t_c = meet if meet is not None else rng.uniform(0.0, T_end)
        cand.add(_walker(rng, Motion(s0=half - v * t_c, v=v), segment=(*start, *end)), (1.0, 0.35))
    # Walkers and cyclists along the road: (lateral range, lift) per side for each style.
    if scene.style in ("urban", "suburban"):
        walk_band, walk_lift = (hw + 0.3, edge - 0.3), kerb
        bike_band, bike_lift = walk_band, kerb
        walk_per_100, bike_per_100 = (8.0, 1.0) if scene.style == "urban" else (3.0, 1.0)
    elif scene.style == "road":
        walk_band, walk_lift = (edge + 0.5, edge + 2.0), 0.0
        bike_band, bike_lift = (hw - 0.7, hw - 0.5), 0.0  # the shoulder, in the road
        walk_per_100, bike_per_100 = 1.0, 0.5
    else:  # campus: on the path and in the strip beside it
        walk_band, walk_lift = (0.3, edge + 1.5), 0.0
        bike_band, bike_lift = (0.3, hw - 0.4), 0.0
        walk_per_100, bike_per_100 = 12.0, 2.0
    for side in (-1.0, 1.0):
        count = rng.poisson(walk_per_100 * density * (hi - lo) / 100.0)
        for s0 in np.sort(rng.uniform(lo, hi, size=count)):
            v = rng.uniform(0.9, 1.7) * rng.choice([-1.0, 1.0])
            m = Motion(s0=s0, v=v, a=rng.uniform(0.0, 0.3), w=rng.uniform(0.5, 1.5), phi=rng.uniform(0, 2 * np.pi))
            cand.add(_walker(rng, m, side * rng.uniform(*walk_band), lift=walk_lift), (1.0, 0.35))
        count = rng.poisson(bike_per_100 * density * (hi - lo) / 100.0)
        for s0 in np.sort(rng.uniform(lo, hi, size=count)):
            # On the shoulder with the traffic of that side; on sidewalks and paths either way.
            sign = side if scene.style == "road" else rng.choice([-1.0, 1.0])
            v = rng.uniform(3.0, 6.0) * sign
            m = Motion(s0=s0, v=v, a=rng.uniform(0.0, 1.0), w=rng.uniform(0.2, 0.8), phi=rng.uniform(0, 2 * np.pi))
            cand.add(_cyclist(rng, m, side * rng.uniform(*bike_band), lift=bike_lift), (1.0, 0.45))
    return Traffic(_accept(cand, scene, road, poses_world, t, T_end, ego), scene.path_xy, scene.ground)


def _smooth(rng: np.random.Generator, t: np.ndarray, amplitude: float, periods: tuple[float, float]) -> np.ndarray:
    """Two random-phase sinusoids over t, |value| <= amplitude."""
    out = np.zeros_like(t, dtype=np.float64)
    for _ in range(2):
        out += np.sin(2.0 * np.pi * t / rng.uniform(*periods) + rng.uniform(0.0, 2.0 * np.pi))
    return 0.5 * amplitude * out


def _accept(cand: _Candidates, scene: Scene, road: Polyline, poses_world: np.ndarray, t: np.ndarray, T_end: float,
            ego: str) -> list[Actor]:
    """The candidates, in order, that keep clear of the static scene (where asked), of the ego and of every actor
    accepted before them, at every time of the drive (every 50 ms)."""
    if not cand.actors:
        return []
    grid = np.arange(0.0, T_end + 0.5 * _GRID_S, _GRID_S)
    probe = Traffic(cand.actors, scene.path_xy, scene.ground)
    xy, yaw, active = probe.planar(grid)  # (G, K, ...)
    half = probe._half + _MARGIN
    # The ego on the grid: its footprint around the sensor, heading along its x axis.
    ego_xy = np.stack([np.interp(grid, t, poses_world[:, i, 3]) for i in range(2)], -1) if len(t) > 1 \
        else np.broadcast_to(poses_world[0, :2, 3], (len(grid), 2))
    heading = np.unwrap(np.arctan2(poses_world[:, 1, 0], poses_world[:, 0, 0]))
    ego_yaw = np.interp(grid, t, heading) if len(t) > 1 else np.full(len(grid), heading[0])
    ego_half = np.array([2.4, 1.0]) if ego == "vehicle" else np.array([0.5, 0.5])
    accepted: list[int] = []
    for k in range(len(cand.actors)):
        on = active[:, k]
        if not on.any():
            continue
        if cand.clearance[k] is not None:
            height, metres = cand.clearance[k]
            path = xy[on, k]
            travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
            marks = np.searchsorted(travelled, np.arange(0.0, travelled[-1], 0.5))  # every half metre of its way
            pts_xy = path[np.unique(np.append(marks, len(path) - 1))]
            pts = np.column_stack([pts_xy, scene.ground.height(pts_xy) + height + probe._lift[k]])
            if scene.distance(pts).min() < metres:
                continue
        if _boxes_overlap(ego_xy[on], ego_yaw[on], ego_half, xy[on, k], yaw[on, k], half[k]).any():
            continue
        if accepted:
            others = np.array(accepted)
            both = on[:, None] & active[:, others]
            close = both & (np.linalg.norm(xy[:, others] - xy[:, k, None], axis=-1)
                            < probe._radius[others] + probe._radius[k] + 2.0 * _MARGIN)
            g, j = np.nonzero(close)
            if len(g) and _boxes_overlap(xy[g, others[j]], yaw[g, others[j]], half[others[j]], xy[g, k], yaw[g, k],
                                         half[k]).any():
                continue
        accepted.append(k)
    return [cand.actors[k] for k in accepted]
