"""Procedural outdoor scenes as triangle meshes in an open3d RaycastingScene.

World frame: x, y horizontal, z up, metres. A scene is a ground heightfield around a road centreline plus
structure on both sides of the road: kerbs / raised sidewalks, buildings or houses, walls, fences and guard
rails, poles and street lights, signs, parked cars, and trees and bushes made of jittered icospheres
(irregular clutter). The scene is static, so scans of it have exact ground truth.

Styles:
- ``'urban'``: wide street with parking lanes and 3.5 m sidewalks, a near-continuous row of tall buildings,
  street lights, parked cars, a few trees.
- ``'suburban'``: houses with gable roofs set back behind hedges and fences, many trees and bushes.
- ``'road'``: country road with sparse structure: poles, signs, guard rails, bushes, trees, few walls.
- ``'campus'``: a footpath between buildings of mixed footprints close by and at odd angles (some L-shaped, so
  corners and courtyards face the path), many trees, low walls, benches, bike racks and lamp posts: the
  short-range, structure-rich surroundings of hand-held and Livox captures, where a street's long facades and
  open road give way to clutter at 3-20 m.

Objects are merged per kind into a handful of meshes, keeping the ray caster's geometry count small; every
triangle carries a reflectance in [0, 1] that the sensor model turns into intensity.

Options (``build_scene``), each drawing from its own generator so that switching one on leaves every other choice
of the scene as it was:
- ``terrain='rough'``: metres of relief, cuttings, embankments and banked bends (:mod:`.terrain`) instead of the
  gentle rolling ground (slopes <= 1.5 %); the same objects, placed on the new ground.
- ``vegetation='dense'``: more vegetation added to the same scene: street trees in pits and planted strips along
  the kerb (urban), front-yard shrubs and trees and more hedges (suburban), hedgerows, thickets and tree lines
  (road), shrub beds and trees along the path (campus). Hedges get lumpy tops (jittered spheres along the ridge).
- ``junctions=(s, ...)``: cross streets at these arc lengths: every object (but the ground and the kerbs) whose
  extent along the road reaches within ``JUNCTION_HALF_WIDTH`` of one is taken out after placement, so crossing
  traffic has a way through (a world with traffic has them, :mod:`.world`); the rest stays as it was.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache
from typing import Protocol

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from .trajectory import Polyline

STYLES = ("urban", "suburban", "road", "campus")
TERRAINS = ("gentle", "rough")
VEGETATION = ("normal", "dense")
JUNCTION_HALF_WIDTH = 6.0
"""Half width (along the road) of the cross street cleared at each junction, metres."""

# Per style: road half width (lanes + parking), sidewalk width and kerb height (the raised strip beside the road).
_ROAD = {
    "urban": {"half_width": 6.0, "sidewalk": 3.5, "kerb_height": 0.14},
    "suburban": {"half_width": 5.0, "sidewalk": 1.8, "kerb_height": 0.12},
    "road": {"half_width": 4.0, "sidewalk": 0.3, "kerb_height": 0.12},
    "campus": {"half_width": 2.0, "sidewalk": 0.6, "kerb_height": 0.05},
}


@dataclass(frozen=True, eq=False)
class GroundModel:
    """Ground height z(x, y) = sum_k a_k sin(w_k . xy + phi_k): smooth rolling terrain (flat when K = 0).

    amplitudes: (K,) metres; wavevectors: (K, 2) rad/m; phases: (K,) rad.
    """

    amplitudes: np.ndarray
    wavevectors: np.ndarray
    phases: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator, flat: bool = False, max_slope: float = 0.015) -> "GroundModel":
        """Three components (wavelengths 400 / 150 / 60 m); the slope never exceeds ``max_slope`` (1.5 %)."""
        if flat:
            return cls(np.zeros(0), np.zeros((0, 2)), np.zeros(0))
        wavelengths = np.array([400.0, 150.0, 60.0])
        slopes = max_slope * np.array([0.5, 0.33, 0.17]) * rng.uniform(0.5, 1.0, size=3)
        angle = rng.uniform(0.0, 2.0 * np.pi, size=3)
        k = 2.0 * np.pi / wavelengths
        return cls(slopes / k, k[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1),
                   rng.uniform(0.0, 2.0 * np.pi, size=3))

    @property
    def flat(self) -> bool:
        """True for the perfectly flat plane z = 0."""
        return len(self.amplitudes) == 0

    def height(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world xy -> (N,) float64 ground z."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.sin(xy @ self.wavevectors.T + self.phases) @ self.amplitudes

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world xy -> (N, 2) float64 (dz/dx, dz/dy)."""
        xy = np.asarray(xy, dtype=np.float64)
        return (np.cos(xy @ self.wavevectors.T + self.phases) * self.amplitudes) @ self.wavevectors


class Ground(Protocol):
    """What a scene needs of its ground: :class:`GroundModel` or :class:`.terrain.RoadTerrain`."""

    @property
    def flat(self) -> bool: ...

    def height(self, xy: np.ndarray) -> np.ndarray: ...

    def gradient(self, xy: np.ndarray) -> np.ndarray: ...


@dataclass(eq=False)
class Scene:
    """A built scene. ``raycasting`` holds one geometry per mesh in ``meshes`` (geometry id = order).

    reflectance: (T,) float32 per triangle of all meshes in id order; ``triangle_offsets[g]`` is the index of
    geometry g's first triangle in it.
    """

    raycasting: o3d.t.geometry.RaycastingScene
    meshes: dict[str, o3d.t.geometry.TriangleMesh]
    reflectance: np.ndarray
    triangle_offsets: np.ndarray
    ground: Ground
    path_xy: np.ndarray
    style: str
    road_half_width: float
    counts: dict[str, int] = field(default_factory=dict)
    sidewalk: float = 0.0
    kerb_height: float = 0.0
    junctions: tuple[float, ...] = ()

    @property
    def edge(self) -> float:
        """Lateral distance from the centreline where the roadside begins (road half width + sidewalk)."""
        return self.road_half_width + self.sidewalk

    @property
    def flat_ground(self) -> bool:
        """True when the ground is the plane z = 0."""
        return self.ground.flat

    @property
    def n_triangles(self) -> int:
        """Total triangle count."""
        return int(len(self.reflectance))

    def ground_height(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world xy -> (N,) ground z (the heightfield mesh follows it to < 1 mm on gentle terrain; see
        :mod:`.terrain` for rough)."""
        return self.ground.height(xy)

    def distance(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N,) float64 distance to the nearest scene triangle."""
        query = o3d.core.Tensor(np.ascontiguousarray(points_world, dtype=np.float32))
        return self.raycasting.compute_distance(query).numpy().astype(np.float64)

    def reflectance_at(self, geometry_ids: np.ndarray, primitive_ids: np.ndarray) -> np.ndarray:
        """Reflectance (K,) float32 of hit triangles given cast_rays' (K,) geometry and primitive ids."""
        return self.reflectance[self.triangle_offsets[geometry_ids.astype(np.int64)]
                                + primitive_ids.astype(np.int64)]


# ---------------------------------------------------------------------------------------------- templates


@cache
def _template(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Unit meshes (vertices (V, 3) float64, triangles (T, 3) int64), base on z = 0 except the sphere."""
    if kind == "box":  # x, y in [-0.5, 0.5], z in [0, 1]
        mesh = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
        v = np.asarray(mesh.vertices) - [0.5, 0.5, 0.0]
    elif kind == "cylinder":  # radius 1 about z, z in [0, 1]
        mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=1.0, height=1.0, resolution=10, split=1)
        v = np.asarray(mesh.vertices) + [0.0, 0.0, 0.5]
    elif kind == "sphere":  # icosphere, 80 triangles, radius 1 about the origin
        mesh = o3d.geometry.TriangleMesh.create_icosahedron(radius=1.0).subdivide_midpoint(1)
        v = np.asarray(mesh.vertices)
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
    else:
        raise KeyError(kind)
    return v.astype(np.float64), np.asarray(mesh.triangles).astype(np.int64)


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _MeshBuilder:
    """Collects triangle soups per mesh group, then builds the ray-casting scene.

    Parts form objects: a part with a kind starts a new object, a part without one belongs to the object before it
    (a tree's crown to its trunk), unless ``obj`` names the object (a facade's relief, added after its row).
    """

    def __init__(self) -> None:
        self.parts: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        self.part_objects: dict[str, list[int]] = {}
        self.object_kinds: list[str | None] = []
        self.counts: dict[str, int] = {}

    @property
    def last_object(self) -> int:
        """Id of the object most recently started."""
        return len(self.object_kinds) - 1

    def add(self, group: str, vertices: np.ndarray, triangles: np.ndarray, reflectance: float | np.ndarray,
            kind: str | None = None, obj: int | None = None) -> None:
        refl = np.broadcast_to(np.asarray(reflectance, dtype=np.float32), (len(triangles),))
        self.parts.setdefault(group, []).append((vertices, triangles, refl))
        if kind is not None:  # object census for Scene.counts; parts of an object pass no kind
            self.counts[kind] = self.counts.get(kind, 0) + 1
        if obj is None:
            if kind is not None or not self.object_kinds:
                self.object_kinds.append(kind)
            obj = self.last_object
        self.part_objects.setdefault(group, []).append(obj)

    def add_template(self, group: str, kind: str, scale: tuple[float, float, float], yaw: float,
                     origin: np.ndarray, reflectance: float, jitter: float = 0.0,
                     rng: np.random.Generator | None = None, label: str | None = None,
                     obj: int | None = None) -> None:
        """A template scaled per axis, optionally jittered radially per vertex, turned by yaw, placed at origin."""
        v, t = _template(kind)
        v = v * np.asarray(scale)
        if jitter > 0.0:
            v = v * (1.0 + rng.uniform(-jitter, jitter, size=(len(v), 1)))
        self.add(group, v @ _yaw_matrix(yaw).T + np.asarray(origin), t, reflectance, label, obj)

    def remove_along(self, path: Polyline, windows: np.ndarray, keep: tuple[str, ...]) -> None:
        """Take out every object with a part in a group not in ``keep`` whose extent in arc length along ``path``
        overlaps one of the (W, 2) [s0, s1] windows."""
        hit: set[int] = set()
        for group, parts in self.parts.items():
            if group in keep:
                continue
            s, _ = path.project(np.concatenate([v[:, :2] for v, _, _ in parts]))
            starts = np.cumsum([0] + [len(v) for v, _, _ in parts[:-1]])
            lo, hi = np.minimum.reduceat(s, starts), np.maximum.reduceat(s, starts)
            overlap = ((lo[:, None] <= windows[None, :, 1]) & (hi[:, None] >= windows[None, :, 0])).any(axis=1)
            hit.update(np.asarray(self.part_objects[group])[overlap].tolist())
        for group in list(self.parts):
            objects = self.part_objects[group]
            kept = [k for k, o in enumerate(objects) if o not in hit]
            self.parts[group] = [self.parts[group][k] for k in kept]
            self.part_objects[group] = [objects[k] for k in kept]
            if not self.parts[group]:
                del self.parts[group], self.part_objects[group]
        for o in hit:
            kind = self.object_kinds[o]
            if kind is not None:
                self.counts[kind] -= 1

    def build(self) -> tuple[o3d.t.geometry.RaycastingScene, dict[str, o3d.t.geometry.TriangleMesh],
                             np.ndarray, np.ndarray]:
        raycasting = o3d.t.geometry.RaycastingScene()
        meshes, refls, offsets, total = {}, [], [], 0
        for group, parts in self.parts.items():
            base = np.cumsum([0] + [len(v) for v, _, _ in parts[:-1]])
            vertices = np.concatenate([v for v, _, _ in parts]).astype(np.float32)
            triangles = np.concatenate([t + b for (_, t, _), b in zip(parts, base)]).astype(np.int32)
            mesh = o3d.t.geometry.TriangleMesh(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
            gid = raycasting.add_triangles(mesh)
            if gid != len(meshes):
                raise RuntimeError(f"unexpected geometry id {gid}")
            meshes[group] = mesh
            offsets.append(total)
            total += len(triangles)
            refls.append(np.concatenate([r for _, _, r in parts]))
        return raycasting, meshes, np.concatenate(refls), np.array(offsets, dtype=np.int64)


# ---------------------------------------------------------------------------------------------- placement


class _Layout:
    """The road and ground that objects are placed against."""

    def __init__(self, path: Polyline, ground: Ground, style: str) -> None:
        self.path = path
        self.ground = ground
        road = _ROAD[style]
        self.half_width = road["half_width"]
        self.sidewalk = road["sidewalk"]
        self.kerb_height = road["kerb_height"]
        self.edge = self.half_width + self.sidewalk  # where the roadside begins
        self.tree = cKDTree(path.position(np.arange(0.0, path.length, 0.5)))

    def frame(self, s: float, lateral: float) -> tuple[np.ndarray, float]:
        """World xy and road heading at arc length s, lateral offset (left positive)."""
        return self.path.offset(np.array([s]), np.array([lateral]))[0], float(self.path.heading(np.array([s]))[0])

    def clear(self, xy: np.ndarray, yaw: float, length: float, depth: float, clearance: float) -> bool:
        """True when a length x depth footprint (length along yaw) keeps ``clearance`` from the centreline."""
        u = np.linspace(-0.5, 0.5, 5)
        corners = np.array([[a * length, b * depth] for a in u for b in (-0.5, 0.5)]
                           + [[a * length, 0.0] for a in (-0.5, 0.5)])
        pts = xy + corners @ _yaw_matrix(yaw)[:2, :2].T
        return bool(self.tree.query(pts)[0].min() >= clearance)

    def base_z(self, xy: np.ndarray, yaw: float, length: float, depth: float) -> float:
        """Lowest ground height under a footprint, less an embedding margin (no gap on slopes)."""
        corners = np.array([[a * length, b * depth] for a in (-0.5, 0.5) for b in (-0.5, 0.5)] + [[0.0, 0.0]])
        return float(self.ground.height(xy + corners @ _yaw_matrix(yaw)[:2, :2].T).min()) - 0.3


def _sweep(builder: _MeshBuilder, group: str, layout: _Layout, s0: float, s1: float,
           profile: np.ndarray, reflectance: float, step: float = 2.0, caps: bool = False,
           label: str | None = None) -> None:
    """Sweep a (P, 2) cross-section of (lateral offset, height above ground) along the road from s0 to s1.

    Each vertex sits at the ground height under it, so kerbs and walls follow the terrain.
    """
    s = np.linspace(s0, s1, max(2, int(np.ceil((s1 - s0) / step)) + 1))
    M, P = len(s), len(profile)
    xy = layout.path.offset(np.repeat(s, P), np.tile(profile[:, 0], M))
    z = layout.ground.height(xy) + np.tile(profile[:, 1], M)
    vertices = np.column_stack([xy, z])
    i = np.arange(M - 1)[:, None] * P + np.arange(P - 1)[None, :]  # quad (segment, profile edge) lower-left
    a, b, c, d = i, i + 1, i + P, i + P + 1
    triangles = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    if caps and P >= 3:  # fan over the (convex) profile at both ends
        fan = np.stack([np.zeros(P - 2, dtype=np.int64), np.arange(1, P - 1), np.arange(2, P)], axis=1)
        triangles = np.concatenate([triangles, fan, fan + (M - 1) * P])
    builder.add(group, vertices, triangles, reflectance, label)


def _ground(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator, extent: float,
            cell: float = 2.0) -> None:
    """Heightfield grid of ``cell`` metres, kept within ``extent`` of the centreline; asphalt on the road."""
    lo = layout.path.xy.min(axis=0) - extent
    hi = layout.path.xy.max(axis=0) + extent
    gx = np.arange(lo[0], hi[0] + cell, cell)
    gy = np.arange(lo[1], hi[1] + cell, cell)
    X, Y = np.meshgrid(gx, gy, indexing="ij")
    xy = np.column_stack([X.ravel(), Y.ravel()])
    vertices = np.column_stack([xy, layout.ground.height(xy)])
    nx, ny = len(gx), len(gy)
    i = (np.arange(nx - 1)[:, None] * ny + np.arange(ny - 1)[None, :]).ravel()  # cell's (x0, y0) vertex
    centres = xy[i] + 0.5 * cell
    dist = layout.tree.query(centres)[0]
    keep = dist <= extent
    i, dist = i[keep], dist[keep]
    a, b, c, d = i, i + ny, i + 1, i + ny + 1  # (x0,y0) (x1,y0) (x0,y1) (x1,y1)
    triangles = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    grass = rng.uniform(0.2, 0.45, size=len(i))
    refl = np.where(dist < layout.half_width, 0.12, grass)
    used, inverse = np.unique(triangles, return_inverse=True)  # drop vertices of the cells cut away
    builder.add("ground", vertices[used], inverse.reshape(-1, 3), np.concatenate([refl, refl]), "ground")


def _kerbs(builder: _MeshBuilder, layout: _Layout) -> None:
    """Raised strip (kerb + sidewalk) along both road edges."""
    w, sw, h = layout.half_width, layout.sidewalk, layout.kerb_height
    for side in (-1.0, 1.0):
        profile = np.array([[w, -0.1], [w, h], [w + sw, h], [w + sw, -0.1]]) * [side, 1.0]
        _sweep(builder, "kerb", layout, 0.0, layout.path.length, profile, 0.45, step=1.0, label="kerbs")


def _box(builder: _MeshBuilder, group: str, layout: _Layout, xy: np.ndarray, yaw: float, length: float,
         depth: float, height: float, reflectance: float, lift: float = 0.0, label: str | None = None) -> float:
    """Box on the ground (embedded below it), top at ground(centre) + lift + height. Returns the top z."""
    base = layout.base_z(xy, yaw, length, depth)
    top = float(layout.ground.height(xy[None])[0]) + lift + height
    builder.add_template(group, "box", (length, depth, top - base), yaw, [xy[0], xy[1], base], reflectance,
                         label=label)
    return top


def _gable_roof(builder: _MeshBuilder, xy: np.ndarray, yaw: float, length: float, depth: float, z0: float,
                rise: float, reflectance: float) -> None:
    """Prism roof over a length x depth footprint at height z0, ridge along the length."""
    L, D = 0.5 * length + 0.3, 0.5 * depth + 0.3  # eaves overhang
    v = np.array([[-L, -D, 0], [L, -D, 0], [L, D, 0], [-L, D, 0], [-L, 0, rise], [L, 0, rise]], dtype=np.float64)
    t = np.array([[0, 1, 5], [0, 5, 4], [2, 3, 4], [2, 4, 5], [0, 4, 3], [1, 2, 5], [0, 3, 2], [0, 2, 1]])
    builder.add("buildings", v @ _yaw_matrix(yaw).T + [xy[0], xy[1], z0], t, reflectance)


def _car(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator, xy: np.ndarray, yaw: float) -> None:
    length, width = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.9)
    refl = rng.uniform(0.1, 0.9)
    ground = float(layout.ground.height(xy[None])[0])
    builder.add_template("cars", "box", (length, width, 0.85), yaw, [xy[0], xy[1], ground + 0.3], refl,
                         label="cars")
    # Cabin sunk 5 cm into the body: no coplanar faces, whose tie in the ray caster could pick either.
    shift = _yaw_matrix(yaw)[:2, 0] * rng.uniform(-0.4, 0.1)
    builder.add_template("cars", "box", (length * 0.55, width - 0.1, rng.uniform(0.5, 0.7)), yaw,
                         [xy[0] + shift[0], xy[1] + shift[1], ground + 1.1], refl)


def _pole(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator, xy: np.ndarray, road_yaw: float,
          side: float, lift: float, light: bool) -> None:
    """Utility pole or street light (with an arm reaching over the road)."""
    radius, height = rng.uniform(0.08, 0.16), rng.uniform(6.0, 9.0)
    base = float(layout.ground.height(xy[None])[0]) - 0.3
    builder.add_template("poles", "cylinder", (radius, radius, height + lift + 0.3), 0.0, [xy[0], xy[1], base],
                         0.5, label="poles")
    if light:
        arm = rng.uniform(1.2, 2.5)
        toward_road = -side * np.array([-np.sin(road_yaw), np.cos(road_yaw)])
        centre = xy + toward_road * 0.5 * arm
        top = base + 0.3 + lift + height
        builder.add_template("poles", "box", (0.12, arm, 0.12), road_yaw, [centre[0], centre[1], top - 0.3], 0.5)


def _sign(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator, xy: np.ndarray, road_yaw: float,
          lift: float) -> None:
    """Post with a plate facing the traffic (retroreflective: high reflectance)."""
    base = float(layout.ground.height(xy[None])[0]) - 0.3
    post = rng.uniform(2.0, 2.8)
    builder.add_template("poles", "cylinder", (0.04, 0.04, post + lift + 0.3), 0.0, [xy[0], xy[1], base], 0.5,
                         label="signs")
    w = rng.uniform(0.5, 0.9)
    builder.add_template("poles", "box", (0.04, w, w), road_yaw, [xy[0], xy[1], base + 0.3 + lift + post - 0.1],
                         0.95)


def _tree(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator, xy: np.ndarray, lift: float = 0.0,
          size: float = 1.0) -> None:
    """Trunk plus a crown of 3-7 jittered icospheres."""
    ground = float(layout.ground.height(xy[None])[0]) + lift
    trunk_r, trunk_h = rng.uniform(0.12, 0.3) * size, rng.uniform(1.8, 3.5) * size
    builder.add_template("vegetation", "cylinder", (trunk_r, trunk_r, trunk_h + 0.5), 0.0,
                         [xy[0], xy[1], ground - 0.3], 0.35, label="trees")
    crown_r = rng.uniform(1.2, 2.5) * size
    centre = np.array([xy[0], xy[1], ground + trunk_h + 0.7 * crown_r])
    for _ in range(rng.integers(3, 8)):
        r = crown_r * rng.uniform(0.45, 0.8)
        offset = rng.normal(0.0, 0.45 * crown_r, size=3) * [1.0, 1.0, 0.6]
        builder.add_template("vegetation", "sphere", (r, r, r * rng.uniform(0.7, 1.1)), rng.uniform(0, 2 * np.pi),
                             centre + offset, rng.uniform(0.25, 0.5), jitter=0.2, rng=rng)


def _bush(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator, xy: np.ndarray,
          lift: float = 0.0) -> None:
    """Cluster of 2-5 small jittered icospheres resting on the ground."""
    ground = float(layout.ground.height(xy[None])[0]) + lift
    for k in range(rng.integers(2, 6)):
        r = rng.uniform(0.3, 0.9)
        off = rng.normal(0.0, 0.6, size=2)
        builder.add_template("vegetation", "sphere", (r, r, r * rng.uniform(0.6, 1.0)), rng.uniform(0, 2 * np.pi),
                             [xy[0] + off[0], xy[1] + off[1], ground + 0.4 * r], rng.uniform(0.25, 0.5),
                             jitter=0.25, rng=rng, label=None if k else "bushes")


def _parked_cars(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator, lateral: float,
                 occupancy: float) -> None:
    """Cars in the parking strip at |lateral| on both sides, one slot per 6.5 m, each taken with ``occupancy``."""
    for side in (-1.0, 1.0):
        for s in np.arange(rng.uniform(0.0, 6.5), layout.path.length, 6.5):
            if rng.random() < occupancy:
                xy, yaw = layout.frame(s, side * (lateral + rng.uniform(-0.15, 0.15)))
                _car(builder, layout, rng, xy, yaw + rng.normal(0.0, 0.03) + (np.pi if rng.random() < 0.5 else 0))


def _row_of_blocks(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator, side: float,
                   frontage: tuple[float, float], depth: tuple[float, float], height: tuple[float, float],
                   setback: tuple[float, float], gap_prob: float, gap: tuple[float, float], roof: bool) -> list:
    """Buildings along one side; returns (s, frontage, setback, depth, centre xy, yaw, height, object id) of
    each."""
    placed = []
    s = rng.uniform(0.0, 5.0)
    while s < layout.path.length:
        f0, d, h, back0 = (rng.uniform(*frontage), rng.uniform(*depth), rng.uniform(*height), rng.uniform(*setback))
        # On the inside of a bend a straight facade cuts into the road: shorten it or set it back first.
        for f, back in ((f0, back0), (f0, back0 + 1.5), (0.6 * f0, back0), (0.6 * f0, back0 + 1.5),
                        (0.4 * f0, back0 + 3.0)):
            xy, yaw = layout.frame(s + 0.5 * f, side * (layout.edge + back + 0.5 * d))
            if layout.clear(xy, yaw, f, d, layout.edge + 0.2):
                break
        else:
            s += 3.0
            continue
        top = _box(builder, "buildings", layout, xy, yaw, f, d, h, rng.uniform(0.2, 0.8), label="buildings")
        if roof:
            _gable_roof(builder, xy, yaw, f, d, top, rng.uniform(1.5, 3.0), rng.uniform(0.1, 0.4))
        placed.append((s, f, back, d, xy, yaw, h, builder.last_object))
        s += f + (rng.uniform(*gap) if rng.random() < gap_prob else 0.0)
    return placed


def _facade(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator, xy: np.ndarray, yaw: float,
            frontage: float, depth: float, height: float, side: float, obj: int | None = None) -> None:
    """Relief on a street front: pilasters every 3-6 m and the odd doorstep, so facades are not bare planes."""
    R = _yaw_matrix(yaw)[:2, :2]
    base = layout.base_z(xy, yaw, frontage, depth)
    ground = float(layout.ground.height(xy[None])[0])
    x = -0.5 * frontage + rng.uniform(0.2, 1.0)
    while x < 0.5 * frontage - 0.2:
        w, p = rng.uniform(0.4, 0.9), rng.uniform(0.2, 0.6)
        local = np.array([x, -side * (0.5 * depth + 0.5 * p)])  # the front faces the road (-side in local y)
        h = height if rng.random() < 0.5 else rng.uniform(3.5, 5.0)
        builder.add_template("buildings", "box", (w, p, ground + h - base), yaw, [*(xy + R @ local), base],
                             rng.uniform(0.2, 0.8), obj=obj)
        if rng.random() < 0.2:
            local = np.array([x + rng.uniform(1.0, 2.0), -side * (0.5 * depth + 0.4)])
            builder.add_template("buildings", "box", (1.5, 0.8, ground + layout.kerb_height + 0.15 - base), yaw,
                                 [*(xy + R @ local), base], 0.4, obj=obj)
        x += rng.uniform(3.0, 6.0)


def _street_furniture(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator, side: float,
                      spacing: float, prob: float) -> None:
    """Bollards, bins, benches, planters and bus shelters on the sidewalk."""
    lift = layout.kerb_height
    for s in np.arange(rng.uniform(0.0, spacing), layout.path.length, spacing):
        if rng.random() >= prob:
            continue
        lateral = side * (layout.half_width + rng.uniform(0.4, max(0.5, layout.sidewalk - 0.6)))
        xy, yaw = layout.frame(s, lateral)
        z = float(layout.ground.height(xy[None])[0]) + lift
        kind = rng.random()
        if kind < 0.3:  # row of bollards along the kerb
            for k in range(rng.integers(2, 5)):
                bxy, _ = layout.frame(s + 1.5 * k, side * (layout.half_width + 0.3))
                builder.add_template("furniture", "cylinder", (0.1, 0.1, 1.2), 0.0, [bxy[0], bxy[1], z - 0.3], 0.6,
                                     label=None if k else "bollards")
        elif kind < 0.55:  # bin
            builder.add_template("furniture", "box", (0.6, 0.6, 1.3), yaw, [xy[0], xy[1], z - 0.3],
                                 rng.uniform(0.2, 0.7), label="bins")
        elif kind < 0.75:  # bench
            builder.add_template("furniture", "box", (1.8, 0.5, 0.8), yaw, [xy[0], xy[1], z - 0.3],
                                 rng.uniform(0.2, 0.6), label="benches")
        elif kind < 0.9:  # planter with a bush
            builder.add_template("furniture", "box", (1.2, 1.2, 0.9), yaw, [xy[0], xy[1], z - 0.3], 0.4,
                                 label="planters")
            _bush(builder, layout, rng, xy, lift=lift + 0.6)
        else:  # bus shelter: back wall, two side walls, roof
            R = _yaw_matrix(yaw)[:2, :2]
            back = xy + R @ np.array([0.0, side * 0.7])
            builder.add_template("furniture", "box", (3.0, 0.08, 2.7), yaw, [back[0], back[1], z - 0.3], 0.7,
                                 label="shelters")
            for end in (-1.45, 1.45):
                wall = xy + R @ np.array([end, 0.0])
                builder.add_template("furniture", "box", (0.08, 1.4, 2.7), yaw, [wall[0], wall[1], z - 0.3], 0.7)
            builder.add_template("furniture", "box", (3.1, 1.6, 0.1), yaw, [xy[0], xy[1], z + 2.4], 0.5)


def _urban(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator) -> None:
    for side in (-1.0, 1.0):
        for _, f, _, d, xy, yaw, h, obj in _row_of_blocks(
                builder, layout, rng, side, frontage=(10.0, 30.0), depth=(10.0, 25.0), height=(8.0, 30.0),
                setback=(0.6, 2.0), gap_prob=0.35, gap=(2.0, 8.0), roof=False):
            _facade(builder, layout, rng, xy, yaw, f, d, h, side, obj)
        sidewalk_mid = side * (layout.half_width + 0.6)
        for s in np.arange(rng.uniform(0.0, 20.0), layout.path.length, rng.uniform(20.0, 35.0)):
            xy, yaw = layout.frame(s, sidewalk_mid)
            _pole(builder, layout, rng, xy, yaw, side, layout.kerb_height, light=True)
        for s in np.arange(rng.uniform(0.0, 12.0), layout.path.length, 12.0):
            if rng.random() < 0.4:
                xy, _ = layout.frame(s + rng.uniform(-2, 2), side * (layout.half_width + layout.sidewalk - 1.2))
                _tree(builder, layout, rng, xy, lift=layout.kerb_height, size=0.8)
            elif rng.random() < 0.15:
                xy, yaw = layout.frame(s, side * (layout.half_width + 0.4))
                _sign(builder, layout, rng, xy, yaw, layout.kerb_height)
        _street_furniture(builder, layout, rng, side, spacing=6.0, prob=0.4)
    _parked_cars(builder, layout, rng, layout.half_width - 1.2, occupancy=0.5)


def _suburban(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator) -> None:
    for side in (-1.0, 1.0):
        houses = _row_of_blocks(builder, layout, rng, side, frontage=(8.0, 14.0), depth=(8.0, 12.0),
                                height=(3.0, 6.0), setback=(5.0, 12.0), gap_prob=1.0, gap=(6.0, 20.0), roof=True)
        for s, f, back, *_ in houses:
            fence = side * (layout.edge + 0.6)
            roll = rng.random()
            if roll < 0.35:  # hedge
                profile = np.array([[0.0, -0.2], [0.0, rng.uniform(0.9, 1.8)], [0.8, 1.2], [0.8, -0.2]])
                _sweep(builder, "vegetation", layout, s, s + f, profile * [side, 1] + [fence, 0],
                       rng.uniform(0.25, 0.45), caps=True, label="hedges")
            elif roll < 0.6:  # fence
                h = rng.uniform(0.8, 1.5)
                profile = np.array([[0.0, -0.2], [0.0, h], [0.05, h], [0.05, -0.2]])
                _sweep(builder, "walls", layout, s, s + f, profile * [side, 1] + [fence, 0],
                       rng.uniform(0.2, 0.6), caps=True, label="fences")
            if back > 6.5 and rng.random() < 0.4:  # car in the driveway, nose to the house
                xy, yaw = layout.frame(s + rng.uniform(0.2, 0.8) * f, side * (layout.edge + 0.5 * back + 0.8))
                _car(builder, layout, rng, xy, yaw + 0.5 * np.pi + rng.normal(0.0, 0.1))
            if rng.random() < 0.5:  # bin or mailbox at the kerb
                xy, yaw = layout.frame(s + rng.uniform(0.0, f), side * (layout.half_width + 0.5))
                builder.add_template("furniture", "box", (0.6, 0.6, 1.3 if rng.random() < 0.5 else 1.5), yaw,
                                     [xy[0], xy[1], float(layout.ground.height(xy[None])[0]) - 0.3 + layout.kerb_height],
                                     rng.uniform(0.2, 0.8), label="bins")
            for _ in range(rng.integers(1, 4)):
                xy, _ = layout.frame(s + rng.uniform(0.0, f), side * (layout.edge + rng.uniform(1.5, max(2.0, back))))
                _tree(builder, layout, rng, xy)
            for _ in range(rng.integers(0, 4)):
                xy, _ = layout.frame(s + rng.uniform(0.0, f), side * (layout.edge + rng.uniform(1.0, max(1.5, back))))
                _bush(builder, layout, rng, xy)
        for s in np.arange(rng.uniform(0.0, 30.0), layout.path.length, rng.uniform(30.0, 50.0)):
            xy, yaw = layout.frame(s, side * (layout.half_width + 0.5))
            _pole(builder, layout, rng, xy, yaw, side, layout.kerb_height, light=rng.random() < 0.5)
    _parked_cars(builder, layout, rng, layout.half_width - 1.0, occupancy=0.25)


def _road(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator) -> None:
    length = layout.path.length
    for side in (-1.0, 1.0):
        for s in np.arange(rng.uniform(0.0, 40.0), length, rng.uniform(40.0, 70.0)):
            xy, yaw = layout.frame(s, side * (layout.edge + rng.uniform(1.0, 2.5)))
            _pole(builder, layout, rng, xy, yaw, side, 0.0, light=False)
        for s in np.arange(rng.uniform(0.0, 100.0), length, rng.uniform(80.0, 150.0)):
            xy, yaw = layout.frame(s, side * (layout.edge + 1.0))
            _sign(builder, layout, rng, xy, yaw, 0.0)
        # Clutter: bushes and trees scattered 2-30 m beyond the edge, denser near the road.
        for s in np.arange(0.0, length, 6.0):
            if rng.random() < 0.45:
                xy, _ = layout.frame(s + rng.uniform(0, 6), side * (layout.edge + 2.0 + rng.exponential(6.0)))
                _bush(builder, layout, rng, xy)
            if rng.random() < 0.3:
                xy, _ = layout.frame(s + rng.uniform(0, 6), side * (layout.edge + 4.0 + rng.exponential(10.0)))
                _tree(builder, layout, rng, xy, size=rng.uniform(0.8, 1.3))
        s = rng.uniform(0.0, 60.0)
        while s < length:  # guard rails (posts + rail) and noise-barrier walls, a few per kilometre
            run = rng.uniform(20.0, 80.0)
            kind = rng.random()
            if kind < 0.35:
                o = side * (layout.edge + 0.8)
                profile = np.array([[0.0, 0.5], [0.0, 0.8], [0.08, 0.8], [0.08, 0.5]]) * [side, 1] + [o, 0]
                _sweep(builder, "walls", layout, s, min(s + run, length), profile, 0.6, caps=True,
                       label="guard_rails")
                for p in np.arange(s, min(s + run, length), 4.0):
                    xy, yaw = layout.frame(p, o + side * 0.1)
                    _box(builder, "walls", layout, xy, yaw, 0.1, 0.1, 0.75, 0.5, label="posts")
            elif kind < 0.55:
                o = side * (layout.edge + rng.uniform(6.0, 15.0))
                h, thick = rng.uniform(2.0, 4.0), 0.3
                profile = np.array([[0.0, -0.3], [0.0, h], [thick, h], [thick, -0.3]]) * [side, 1] + [o, 0]
                _sweep(builder, "walls", layout, s, min(s + run, length), profile, rng.uniform(0.2, 0.6),
                       caps=True, label="walls")
            s += run + rng.uniform(60.0, 250.0)
    for side in (-1.0, 1.0):  # an occasional car on the shoulder
        for s in np.arange(rng.uniform(0.0, 150.0), length, rng.uniform(120.0, 250.0)):
            xy, yaw = layout.frame(s, side * (layout.edge + 1.5))
            _car(builder, layout, rng, xy, yaw)


def _campus(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator) -> None:
    length = layout.path.length
    for side in (-1.0, 1.0):
        s = rng.uniform(0.0, 8.0)
        while s < length:  # buildings 2-14 m back, turned off the path's direction, some with a wing
            f, d, h = rng.uniform(8.0, 35.0), rng.uniform(8.0, 20.0), rng.uniform(4.0, 20.0)
            back, turn = rng.uniform(2.0, 14.0), rng.uniform(-0.5, 0.5)
            xy, yaw = layout.frame(s + 0.5 * f, side * (layout.edge + back + 0.5 * d))
            if layout.clear(xy, yaw + turn, f, d, layout.edge + 1.0):
                _box(builder, "buildings", layout, xy, yaw + turn, f, d, h, rng.uniform(0.2, 0.8), label="buildings")
                if rng.random() < 0.4:  # a wing at one end, at right angles: an L with a corner facing the path
                    R = _yaw_matrix(yaw + turn)[:2, :2]
                    end = rng.choice([-1.0, 1.0])
                    wing_d = rng.uniform(6.0, 12.0)
                    wxy = xy + R @ np.array([end * (0.5 * f - 0.5 * wing_d), -side * (0.5 * d + 0.5 * wing_d)])
                    if layout.clear(wxy, yaw + turn, wing_d, wing_d, layout.edge + 1.0):
                        _box(builder, "buildings", layout, wxy, yaw + turn, wing_d, wing_d, h * rng.uniform(0.5, 1.0),
                             rng.uniform(0.2, 0.8))
            s += f + rng.uniform(3.0, 15.0)
        for s in np.arange(rng.uniform(0.0, 5.0), length, 5.0):  # trees and bushes in the strip beside the path
            if rng.random() < 0.5:
                xy, _ = layout.frame(s + rng.uniform(0, 5), side * (layout.edge + rng.uniform(0.8, 6.0)))
                _tree(builder, layout, rng, xy, size=rng.uniform(0.6, 1.2))
            if rng.random() < 0.35:
                xy, _ = layout.frame(s + rng.uniform(0, 5), side * (layout.edge + rng.uniform(0.5, 4.0)))
                _bush(builder, layout, rng, xy)
        for s in np.arange(rng.uniform(0.0, 15.0), length, rng.uniform(15.0, 25.0)):
            xy, yaw = layout.frame(s, side * (layout.half_width + 0.3))
            _pole(builder, layout, rng, xy, yaw, side, 0.0, light=True)
        s = rng.uniform(0.0, 20.0)
        while s < length:  # low walls and planters' edges along the path
            run = rng.uniform(4.0, 20.0)
            h, o = rng.uniform(0.4, 1.2), side * (layout.edge + rng.uniform(0.2, 1.5))
            profile = np.array([[0.0, -0.2], [0.0, h], [0.3, h], [0.3, -0.2]]) * [side, 1] + [o, 0]
            _sweep(builder, "walls", layout, s, min(s + run, length), profile, rng.uniform(0.3, 0.6), step=1.0,
                   caps=True, label="walls")
            s += run + rng.uniform(10.0, 40.0)
        for s in np.arange(rng.uniform(0.0, 10.0), length, 10.0):  # benches and bike racks at the path's edge
            if rng.random() < 0.3:
                xy, yaw = layout.frame(s, side * (layout.half_width + 0.4))
                if rng.random() < 0.5:
                    builder.add_template("furniture", "box", (1.8, 0.5, 0.8), yaw,
                                         [xy[0], xy[1], float(layout.ground.height(xy[None])[0]) - 0.3],
                                         rng.uniform(0.2, 0.6), label="benches")
                else:
                    for k in range(int(rng.integers(3, 7))):
                        bxy, byaw = layout.frame(s + 0.8 * k, side * (layout.half_width + 0.5))
                        builder.add_template("furniture", "box", (0.05, 0.8, 1.1), byaw,
                                             [bxy[0], bxy[1], float(layout.ground.height(bxy[None])[0]) - 0.3], 0.7,
                                             label=None if k else "bike_racks")


_PLACERS = {"urban": _urban, "suburban": _suburban, "road": _road, "campus": _campus}


def _lumpy_hedge(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator, s0: float, s1: float,
                 lateral: float, side: float, height: float, depth: float) -> None:
    """Hedge from s0 to s1 at |lateral| (growing away from the road): a swept block plus jittered spheres along
    its top and road-facing side, so it is not a clean prism."""
    profile = np.array([[0.0, -0.2], [0.0, 0.85 * height], [depth, height], [depth, -0.2]])
    _sweep(builder, "vegetation", layout, s0, s1, profile * [side, 1.0] + [lateral, 0.0], rng.uniform(0.25, 0.45),
           caps=True, label="hedges")
    for s in np.arange(s0 + rng.uniform(0.0, 1.0), s1, rng.uniform(1.2, 2.0)):
        r = rng.uniform(0.3, 0.6)
        xy, _ = layout.frame(s, lateral + side * rng.uniform(0.1, 0.6) * depth)
        z = float(layout.ground.height(xy[None])[0]) + height * rng.uniform(0.7, 0.95)
        builder.add_template("vegetation", "sphere", (r, r, r * rng.uniform(0.6, 1.0)), rng.uniform(0, 2 * np.pi),
                             [xy[0], xy[1], z], rng.uniform(0.25, 0.5), jitter=0.25, rng=rng)


def _dense_vegetation(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator, style: str) -> None:
    """Vegetation on top of a style's own (module docstring), kept where each style has free ground: the
    sidewalk's tree pits and kerb strip (urban), front yards (suburban, houses stand >= 5 m back), the open verge
    (road) and the strip beside the path (campus)."""
    length, edge, hw = layout.path.length, layout.edge, layout.half_width
    for side in (-1.0, 1.0):
        if style == "urban":
            for s in np.arange(rng.uniform(0.0, 8.0), length, rng.uniform(6.0, 9.0)):
                if rng.random() < 0.8:  # street tree in a pit, a bush at its foot now and then
                    xy, _ = layout.frame(s + rng.uniform(-1.0, 1.0), side * (hw + layout.sidewalk - 1.2))
                    _tree(builder, layout, rng, xy, lift=layout.kerb_height, size=rng.uniform(0.7, 1.1))
                    if rng.random() < 0.4:
                        _bush(builder, layout, rng, xy, lift=layout.kerb_height)
            s = rng.uniform(0.0, 30.0)
            while s < length:  # planted strips along the kerb
                run = rng.uniform(5.0, 15.0)
                _lumpy_hedge(builder, layout, rng, s, min(s + run, length), side * (hw + 0.25), side,
                             rng.uniform(0.5, 0.9), 0.6)
                s += run + rng.uniform(15.0, 50.0)
        elif style == "suburban":
            _bushes_and_trees(builder, layout, rng, length, side,
                              0.6, lambda: edge + rng.uniform(1.0, 4.5),
                              0.3, lambda: edge + rng.uniform(1.5, 4.5), lambda: rng.uniform(0.6, 1.1))
            s = rng.uniform(0.0, 20.0)
            while s < length:
                run = rng.uniform(8.0, 30.0)
                _lumpy_hedge(builder, layout, rng, s, min(s + run, length), side * (edge + 0.3), side,
                             rng.uniform(1.0, 2.0), rng.uniform(0.6, 1.0))
                s += run + rng.uniform(5.0, 25.0)
        elif style == "road":
            s = rng.uniform(0.0, 20.0)
            while s < length:  # hedgerows with gaps
                run = rng.uniform(20.0, 90.0)
                _lumpy_hedge(builder, layout, rng, s, min(s + run, length), side * (edge + rng.uniform(1.5, 4.0)),
                             side, rng.uniform(1.2, 2.5), rng.uniform(0.8, 1.5))
                s += run + rng.uniform(5.0, 40.0)
            _bushes_and_trees(builder, layout, rng, length, side,  # thickets and tree lines
                              0.6, lambda: edge + 1.0 + rng.exponential(4.0),
                              0.45, lambda: edge + 3.0 + rng.exponential(6.0), lambda: rng.uniform(0.8, 1.4))
        else:  # campus
            _bushes_and_trees(builder, layout, rng, length, side,
                              0.55, lambda: edge + rng.uniform(0.5, 2.0),
                              0.25, lambda: edge + rng.uniform(1.0, 2.0), lambda: rng.uniform(0.5, 0.9))


def _bushes_and_trees(builder: _MeshBuilder, layout: _Layout, rng: np.random.Generator, length: float, side: float,
                      bush_p: float, bush_lateral, tree_p: float, tree_lateral, tree_size) -> None:
    """Every 3 m along one side: a bush with probability ``bush_p`` and a tree with ``tree_p``, their lateral
    offsets and the tree's size drawn by the callables (in this order, so a world's draws do not change)."""
    for s in np.arange(0.0, length, 3.0):
        if rng.random() < bush_p:
            xy, _ = layout.frame(s + rng.uniform(0, 3), side * bush_lateral())
            _bush(builder, layout, rng, xy)
        if rng.random() < tree_p:
            xy, _ = layout.frame(s + rng.uniform(0, 3), side * tree_lateral())
            _tree(builder, layout, rng, xy, size=tree_size())


def build_scene(rng: np.random.Generator, style: str, path_xy: np.ndarray, flat_ground: bool = False,
                ground_extent_m: float = 90.0, terrain: str = "gentle", vegetation: str = "normal",
                terrain_rng: np.random.Generator | None = None,
                vegetation_rng: np.random.Generator | None = None, junctions: tuple[float, ...] = ()) -> Scene:
    """Build a scene around a road.

    Args:
        rng: the only source of randomness of the default scene.
        style: one of ``STYLES`` (module docstring).
        path_xy: (M, 2) road centreline, world frame.
        flat_ground: the plane z = 0 instead of rolling terrain (for judging global registration, where
            undulations would give local methods an unrealistic hold).
        ground_extent_m: the ground mesh covers points within this distance of the centreline.
        terrain: ``'gentle'`` (rolling, <= 1.5 %) or ``'rough'`` (:mod:`.terrain`; needs ``terrain_rng``).
        vegetation: ``'normal'`` (the style's own) or ``'dense'`` (more added; needs ``vegetation_rng``).
        terrain_rng, vegetation_rng: the options' own streams; ``rng`` makes the same draws either way, so the
            options change the relief or add vegetation and leave the rest of the scene as it was.
        junctions: arc lengths of cross streets to clear (module docstring).
    """
    if style not in _PLACERS:
        raise ValueError(f"unknown style {style!r}; choose from {STYLES}")
    if terrain not in TERRAINS or vegetation not in VEGETATION:
        raise ValueError(f"terrain must be one of {TERRAINS} and vegetation one of {VEGETATION}, "
                         f"got {terrain!r}, {vegetation!r}")
    if terrain == "rough" and flat_ground:
        raise ValueError("flat_ground and terrain='rough' exclude each other")
    path = Polyline(path_xy)
    ground: Ground = GroundModel.random(rng, flat=flat_ground)
    road = _ROAD[style]
    if terrain == "rough":
        from .terrain import RoadTerrain  # it builds on GroundModel above

        if terrain_rng is None:
            raise ValueError("terrain='rough' needs terrain_rng")
        ground = RoadTerrain.random(terrain_rng, path.xy, inner=road["half_width"] + road["sidewalk"] + 1.0)
    layout = _Layout(path, ground, style)
    builder = _MeshBuilder()
    _ground(builder, layout, rng, ground_extent_m)
    _kerbs(builder, layout)
    _PLACERS[style](builder, layout, rng)
    if vegetation == "dense":
        if vegetation_rng is None:
            raise ValueError("vegetation='dense' needs vegetation_rng")
        _dense_vegetation(builder, layout, vegetation_rng, style)
    junctions = tuple(float(j) for j in junctions)
    if junctions:
        windows = np.array(junctions)[:, None] + [-JUNCTION_HALF_WIDTH, JUNCTION_HALF_WIDTH]
        builder.remove_along(path, windows, keep=("ground", "kerb"))
    raycasting, meshes, reflectance, offsets = builder.build()
    return Scene(raycasting=raycasting, meshes=meshes, reflectance=reflectance, triangle_offsets=offsets,
                 ground=ground, path_xy=path.xy, style=style, road_half_width=layout.half_width,
                 counts=dict(builder.counts), sidewalk=layout.sidewalk, kerb_height=layout.kerb_height,
                 junctions=junctions)
