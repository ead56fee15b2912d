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
- crossing cars at the scene's junctions (``Scene.junctions``, cross streets cleared of objects; in a scene
  without any, at spots where a corridor across the road happens to be clear for >= 3 m beyond both sidewalks),
  timed to cross before or after the ego passes; crossing pedestrians at crosswalks (at the junctions);
- pedestrians and cyclists on the sidewalks (on the verge and the shoulder of a country road, on and beside a
  campus path), both directions, 0.9-1.7 m/s and 3-6 m/s.
No actor overlaps the ego or another actor at any time of the drive (oriented footprints, tested every 50 ms),
and walkers, cyclists and crossing traffic keep clear of the static scene (probes at their legs, body and head).
A candidate tries a few alternatives (other lateral offsets, other crossing times); a walker or cyclist whose
way is blocked by street furniture further on keeps its longest clear stretch of time (>= 4 s, 3 s), appearing
and vanishing at its ends as if through a doorway; a candidate with no acceptable alternative is dropped.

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
# Static clearance probes, (metres forward of the centre, height above the feet, metres kept from the static scene),
# each kept less than its height so the ground itself passes: legs, torso and head of a walker (benches are 0.5 m,
# bins 1 m tall, tree crowns hang down to ~1.3 m), the wheels and rider of a cyclist, a car's body above a kerb.
_WALKER_PROBES = ((0.0, 0.4, 0.25), (0.0, 1.2, 0.3), (0.0, 1.75, 0.2))
_CYCLIST_PROBES = tuple((x, h, c) for x in (-0.6, 0.0, 0.6) for h, c in ((0.45, 0.3), (1.2, 0.35))) \
    + ((0.0, 1.75, 0.2),)
_CAR_PROBES = ((-1.2, 1.4, 1.15), (0.0, 1.4, 1.15), (1.2, 1.4, 1.15))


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
    def _spline(self) -> tuple[PchipInterpolator, np.ndarray]:
        """The pchip and its speed at the first and the last knot."""
        spline = PchipInterpolator(np.asarray(self.knots_t), np.asarray(self.knots_s), extrapolate=False)
        return spline, spline.derivative()(np.array([self.knots_t[0], self.knots_t[-1]]))

    def at(self, t: np.ndarray) -> np.ndarray:
        """(N,) times -> (N,) float64 arc lengths."""
        t = np.asarray(t, dtype=np.float64)
        if not self.knots_t:
            return self.s0 + self.v * t + self.a * np.sin(self.w * t + self.phi)
        kt = self.knots_t
        spline, rate = self._spline
        s = spline(np.clip(t, kt[0], kt[-1]))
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
    ground (a raised sidewalk's kerb height); window: (t0, t1) drive times outside which the actor does not exist
    (a walker who steps out of a doorway and into another, where the sidewalk is blocked beyond), None: always.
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
    window: tuple[float, float] | None = None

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
        self._window = np.array([a.window if a.window is not None else (-np.inf, np.inf) for a in self.actors]
                                ).reshape(K, 2)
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

    def planar(self, times: np.ndarray, subset: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Footprints at (S,) times: xy (S, K, 2) world, yaw (S, K) of the body x axis, active (S, K) bool; of the
        actors ``subset`` (K,) int indices only, when given."""
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        ids = np.arange(len(self.actors)) if subset is None else np.asarray(subset, dtype=np.int64)
        S, K = len(t), len(ids)
        wave, on_road = self._wave[ids], self._on_road[ids]
        s = np.empty((S, K))
        s0, v, a, w, phi = self._wave_params[ids[wave]].T
        s[:, wave] = s0 + v * t[:, None] + a * np.sin(w * t[:, None] + phi)
        for col in np.flatnonzero(~wave):
            s[:, col] = self.actors[ids[col]].motion.at(t)
        xy = np.empty((S, K, 2))
        yaw = np.empty((S, K))
        if on_road.any():
            s_road = s[:, on_road]
            lateral = np.broadcast_to(self._lateral[ids[on_road]], s_road.shape)
            xy[:, on_road] = self.road.offset(s_road.ravel(), lateral.ravel()).reshape(S, -1, 2)
            yaw[:, on_road] = self.road.heading(s_road)
        seg = ids[~on_road]
        if len(seg):
            xy[:, ~on_road] = self._seg_start[seg] + s[:, ~on_road, None] * self._seg_dir[seg]
            yaw[:, ~on_road] = np.arctan2(self._seg_dir[seg, 1], self._seg_dir[seg, 0])
        yaw = yaw + np.where(self._backwards[ids], np.pi, 0.0)
        window = self._window[ids]
        active = (s >= 0.0) & (s <= self._extent[ids]) & (t[:, None] >= window[:, 0]) & (t[:, None] <= window[:, 1])
        return xy, yaw, active

    def poses(self, times: np.ndarray, subset: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Poses at (S,) times: T_world_actor (S, K, 4, 4) float64 and active (S, K) bool (of ``subset`` only, as
        :meth:`planar`).

        Height: the ground (+ lift); vehicles pitch and roll with the ground's slope, walkers and cyclists stay
        upright."""
        ids = np.arange(len(self.actors)) if subset is None else np.asarray(subset, dtype=np.int64)
        xy, yaw, active = self.planar(times, ids)
        S, K = yaw.shape
        z = self.ground.height(xy.reshape(-1, 2)).reshape(S, K) + self._lift[ids]
        pitch = np.zeros((S, K))
        roll = np.zeros((S, K))
        vehicle = self._vehicle[ids]
        if vehicle.any():
            veh = np.broadcast_to(vehicle, (S, K))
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
        # 5 m more: what the fastest actor covers in a sweep, so culling at the first slice loses none later on.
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
        T, _ = self.poses(slice_times, chosen)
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
            for key in ("segment", "window"):
                if d[key] is None:
                    del d[key]
                else:
                    d[key] = list(d[key])
            out.append(d)
        return out

    @classmethod
    def from_json(cls, data: Sequence[dict[str, Any]], path_xy: np.ndarray, ground: Ground) -> "Traffic":
        """Rebuild from :meth:`to_json` and the world's (M, 2) centreline and ground."""
        actors = []
        for d in data:
            m = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d["motion"].items()}
            seg, window = d.get("segment"), d.get("window")
            actors.append(Actor(**{**d, "motion": Motion(**m), "segment": None if seg is None else tuple(seg),
                                   "window": None if window is None else tuple(window)}))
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
class _Candidate:
    """An actor proposed for a drive: alternatives tried in turn (e.g. other lateral offsets), the static clearance
    it needs (probes (forward, height above its feet, metres), or None: its path is clear by construction), and the
    shortest time window it may be cut to where the static scene blocks its way (None: never cut)."""

    variants: list[Actor]
    clearance: tuple[tuple[float, float, float], ...] | None = None
    min_window_s: float | None = None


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
    cand: list[_Candidate] = []
    t = np.asarray(times_ns, dtype=np.float64) * 1e-9
    T_end = float(t[-1]) + 0.1  # the last sweep runs a period past its stamp
    ego_xy = poses_world[:, :2, 3]
    s_e, _ = road.project(ego_xy)
    lo, hi = max(0.0, float(s_e.min()) - 150.0), min(L, float(s_e.max()) + 150.0)
    ego_speed = float((s_e[-1] - s_e[0]) / (t[-1] - t[0])) if len(t) > 1 else 10.0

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
        cand.append(_Candidate([_vehicle(rng, Motion(knots_t=knots_t, knots_s=tuple(float(x) for x in base_s + gap)),
                                         -LANE_OFFSET)]))
        if rng.random() < 0.5:
            g0 = rng.uniform(10.0, 20.0)
            gap = g0 + _smooth(rng, kt, 2.0, (6.0, 15.0))
            cand.append(_Candidate([_vehicle(rng, Motion(knots_t=knots_t,
                                                         knots_s=tuple(float(x) for x in base_s - gap)),
                                             -LANE_OFFSET)]))
    if cars:  # oncoming platoon: a common speed, so no car catches up with the one ahead
        v = rng.uniform(8.0, 14.0)
        s = hi + v * T_end - rng.uniform(0.0, 30.0)
        while s > lo:
            a = rng.uniform(0.0, 1.5)
            m = Motion(s0=s, v=-v, a=a, w=rng.uniform(0.15, 0.5), phi=rng.uniform(0, 2 * np.pi))
            cand.append(_Candidate([_vehicle(rng, m, LANE_OFFSET, van_prob=0.15)]))
            s -= rng.uniform(18.0, 60.0) / density
        # Crossing cars at the junctions ahead of (and just behind) the drive; in a world without junctions, at
        # spots where a way across happens to be clear.
        span = (max(30.0, float(s_e.min()) - 30.0), min(L - 30.0, float(s_e.max()) + 60.0))
        spots = [j for j in scene.junctions if span[0] <= j <= span[1]]
        if not scene.junctions and span[1] > span[0]:
            n = int(np.ceil((span[1] - span[0]) / 120.0 * density))
            spots = list(rng.uniform(*span, size=4 * n))
        for sj in spots:
            extent = _corridor(scene, road, float(sj), 1.4, 1.15)
            if extent is None or min(extent) < edge + 3.0:
                continue
            if not scene.junctions:
                if n == 0:
                    break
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
                variants = []
                for _ in range(4):  # crossing before or after the ego passes, whichever keeps clear
                    meet = ego_s(sj - rng.uniform(-30.0, 60.0))
                    t_c = meet if meet is not None else rng.uniform(0.0, T_end)
                    variants.append(_vehicle(rng, Motion(s0=to_centre - v * t_c, v=v),
                                             segment=tuple(float(x) for x in (*start, *end))))
                cand.append(_Candidate(variants, _CAR_PROBES))
    # Crossing pedestrians at crosswalks (sidewalk to sidewalk; on a campus path, strip to strip): at the
    # junctions, one or two each, where a world has them; else anywhere (and dropped where the way is blocked).
    half = edge - 0.3 if cars else edge + 1.5
    span = (max(10.0, float(s_e.min()) - 20.0), min(L - 10.0, float(s_e.max()) + 50.0))
    if scene.junctions:
        crossings = [j + rng.uniform(-4.0, 4.0) for j in scene.junctions if span[0] <= j <= span[1]
                     for _ in range(1 + int(rng.random() < 0.5))]
    else:
        n = int(np.ceil(max(span[1] - span[0], 0.0) / (80.0 if scene.style in ("urban", "campus") else 200.0)
                        * density))
        crossings = list(rng.uniform(*span, size=n)) if span[1] > span[0] else []
    for sc in crossings:
        centre = road.position(np.array([sc]))[0]
        h = float(road.heading(np.array([sc]))[0])
        normal = np.array([-np.sin(h), np.cos(h)])
        start, end = centre - half * normal, centre + half * normal
        if rng.random() < 0.5:
            start, end = end, start
        v = rng.uniform(1.0, 1.6)
        variants = []
        for _ in range(3):
            meet = ego_s(sc - rng.uniform(-20.0, 50.0))
            t_c = meet if meet is not None else rng.uniform(0.0, T_end)
            variants.append(_walker(rng, Motion(s0=half - v * t_c, v=v),
                                    segment=tuple(float(x) for x in (*start, *end))))
        cand.append(_Candidate(variants, _WALKER_PROBES))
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
            m = Motion(s0=float(s0), v=float(v), a=rng.uniform(0.0, 0.3), w=rng.uniform(0.5, 1.5),
                       phi=rng.uniform(0, 2 * np.pi))
            walker = _walker(rng, m, 0.0, lift=walk_lift)
            cand.append(_Candidate([dataclasses.replace(walker, lateral=float(side * lat))
                                    for lat in rng.uniform(*walk_band, size=3)], _WALKER_PROBES, 4.0))
        count = rng.poisson(bike_per_100 * density * (hi - lo) / 100.0)
        for s0 in np.sort(rng.uniform(lo, hi, size=count)):
            # On the shoulder with the traffic of that side; on sidewalks and paths either way.
            sign = side if scene.style == "road" else rng.choice([-1.0, 1.0])
            v = rng.uniform(3.0, 6.0) * sign
            m = Motion(s0=float(s0), v=float(v), a=rng.uniform(0.0, 1.0), w=rng.uniform(0.2, 0.8),
                       phi=rng.uniform(0, 2 * np.pi))
            rider = _cyclist(rng, m, 0.0, lift=bike_lift)
            cand.append(_Candidate([dataclasses.replace(rider, lateral=float(side * lat))
                                    for lat in rng.uniform(*bike_band, size=3)], _CYCLIST_PROBES, 3.0))
    return Traffic(_accept(cand, scene, poses_world, t, T_end, ego), scene.path_xy, scene.ground)


def _smooth(rng: np.random.Generator, t: np.ndarray, amplitude: float, periods: tuple[float, float]) -> np.ndarray:
    """Two random-phase sinusoids over t, |value| <= amplitude."""
    out = np.zeros_like(t, dtype=np.float64)
    for _ in range(2):
        out += np.sin(2.0 * np.pi * t / rng.uniform(*periods) + rng.uniform(0.0, 2.0 * np.pi))
    return 0.5 * amplitude * out


def _accept(cand: list[_Candidate], scene: Scene, poses_world: np.ndarray, t: np.ndarray, T_end: float,
            ego: str) -> list[Actor]:
    """For each candidate in order, its first variant that keeps clear of the static scene (where asked; else cut
    to its longest clear time window, if that is long enough), of the ego and of every actor accepted before it,
    at every time of the drive (every 50 ms)."""
    flat = [a for c in cand for a in c.variants]
    if not flat:
        return []
    grid = np.arange(0.0, T_end + 0.5 * _GRID_S, _GRID_S)
    probe = Traffic(flat, scene.path_xy, scene.ground)
    xy, yaw, active = probe.planar(grid)  # (G, K, ...) over every variant
    half = probe._half + _MARGIN
    # The ego on the grid: its footprint around the sensor, heading along its x axis.
    ego_xy = np.stack([np.interp(grid, t, poses_world[:, i, 3]) for i in range(2)], -1) if len(t) > 1 \
        else np.broadcast_to(poses_world[0, :2, 3], (len(grid), 2))
    heading = np.unwrap(np.arctan2(poses_world[:, 1, 0], poses_world[:, 0, 0]))
    ego_yaw = np.interp(grid, t, heading) if len(t) > 1 else np.full(len(grid), heading[0])
    ego_half = np.array([2.4, 1.0]) if ego == "vehicle" else np.array([0.5, 0.5])
    accepted: list[tuple[int, Actor]] = []  # (column in the probe, the actor as accepted)
    on_accepted: list[np.ndarray] = []  # (G,) when each accepted actor exists
    k = 0
    for c in cand:
        columns = range(k, k + len(c.variants))
        k += len(c.variants)
        for col in columns:
            actor, on = flat[col], active[:, col].copy()
            if not on.any():
                continue
            if c.clearance is not None:
                g = np.flatnonzero(on)[::2]  # every 0.1 s of its way: a cyclist's 0.6 m at most
                forward = np.stack([np.cos(yaw[g, col]), np.sin(yaw[g, col])], axis=-1)
                near = np.zeros(len(g), dtype=bool)
                for x in sorted({x for x, _, _ in c.clearance}):
                    at = xy[g, col] + x * forward
                    feet = scene.ground.height(at) + actor.lift
                    for height, metres in ((h, m) for px, h, m in c.clearance if px == x):
                        near |= scene.distance(np.column_stack([at, feet + height])) < metres
                blocked = np.zeros(len(grid), dtype=bool)
                for shift in (-1, 0, 1):  # a blocked sample blocks the unsampled steps beside it as well
                    blocked[np.clip(g + shift, 0, len(grid) - 1)[near]] = True
                if blocked.any():
                    window = _longest_run(on & ~blocked)
                    if c.min_window_s is None or window is None or (window[1] - window[0]) * _GRID_S < c.min_window_s:
                        continue
                    on[:] = False
                    on[window[0]:window[1]] = True
                    actor = dataclasses.replace(actor, window=(float(grid[window[0]]), float(grid[window[1] - 1])))
            if _boxes_overlap(ego_xy[on], ego_yaw[on], ego_half, xy[on, col], yaw[on, col], half[col]).any():
                continue
            if accepted:
                others = np.array([a for a, _ in accepted])
                both = on[:, None] & np.stack(on_accepted, axis=1)
                close = both & (np.linalg.norm(xy[:, others] - xy[:, col, None], axis=-1)
                                < probe._radius[others] + probe._radius[col] + 2.0 * _MARGIN)
                gi, j = np.nonzero(close)
                if len(gi) and _boxes_overlap(xy[gi, others[j]], yaw[gi, others[j]], half[others[j]], xy[gi, col],
                                              yaw[gi, col], half[col]).any():
                    continue
            accepted.append((col, actor))
            on_accepted.append(on)
            break
    return [a for _, a in accepted]


def _longest_run(mask: np.ndarray) -> tuple[int, int] | None:
    """[start, stop) of the longest run of True in a (G,) mask, None when it has none."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    if not len(edges):
        return None
    starts, stops = edges[::2], edges[1::2]
    best = int(np.argmax(stops - starts))
    return int(starts[best]), int(stops[best])
