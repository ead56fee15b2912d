"""Calibrated acceptance: does a registration result's own evidence say its pose is right?

Both backends always return *a* transform; RANSAC on descriptors of an unseen domain (an indoor fragment, a sparse
sensor) still finds a hypothesis. ``success`` must mean the pose is right (< 5 deg and < 2 m), so every result
past the backend's own checks (too few points, coarse support, degeneracy) is judged here from an
:class:`Evidence` record that both backends fill in the same way:

- geometry after the final alignment, on the backend's voxelised clouds (0.3 m): ``overlap`` (fraction of source
  points with a target point within the gate of two voxels), ``overlap_rmse`` (RMSE of those distances [m]),
  ``structure_overlap`` (the same fraction over the source points on non-horizontal surfaces — walls, poles,
  trunks — whose normal, rotated into the target frame, has |n_z| < 0.7: the ground overlaps under almost any
  yaw, the structure does not), ``normal_agreement`` (fraction of overlapping points whose normal agrees with
  the target's within 30 deg), ``visible_structure_overlap`` (the structure overlap counted only over the source
  structure points that the target's sensor could have seen: :func:`visibility`; a right pose of two scans that
  share 30 % of their view has a low structure overlap but a high visible one, a wrong pose puts structure where the
  target saw empty space) and ``free_space_violation`` (the fraction of those visible source points lying in front
  of the target's first return in their direction, i.e. in space the target saw through);
- the stages: ``coarse_inliers`` / ``coarse_inlier_ratio`` (RANSAC inliers, and per putative match),
  ``fine_inliers`` / ``fine_inlier_ratio`` (HD2Reg: local F^L matches within the gate after the final
  transform, and per local match; FPFH: ICP correspondences and ICP fitness), ``coarse_final_deg`` /
  ``coarse_final_m`` (how far the refinement moved the coarse transform);
- HD2Reg's scores: ``inlier_overlap_score`` and ``inlier_saliency`` (mean O and S^H over both ends of the coarse
  inliers; NaN for FPFH).

:func:`accept` compares it with the thresholds of ``config.acceptance`` (per backend where the evidence differs)
and returns '' or the reason, e.g. ``"acceptance: structure overlap 0.08 < 0.6"``. The thresholds were chosen by
``scripts/calibrate_acceptance.py`` on held-out correct and wrong results; docs/ACCEPTANCE.md holds the
false-accept / false-reject rates they give. Shipped, for both backends: free-space violation <= 0.03, structure
overlap >= 0.35 and normal agreement >= 0.6, and for FPFH overlap >= 0.4 (the alignment's own geometry; the stage
tests are there, off). The free-space test carries the weight since the Livox-protocol pairs joined the
calibration: a right pose of two scans that share a third of their view has a structure overlap near a third, so
the old structure overlap >= 0.6 rejected it, while a wrong pose puts structure where the target saw through. A
threshold of 0 switches its test off; evidence that a backend does not produce (NaN) is not tested. Calls with an
initial guess (odometry's registrations) have their own free-space threshold
(``with_prior_max_free_space_violation``): a deskewed sweep keeps residual distortion that puts points of a right
pose in front of the target's returns. Its default is the pairs' 0.03: a looser one lowered the drift of distorted
hand-held walks and published more bad steps.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.se3 import invert, rotation_angle_deg

STRUCTURE_MAX_ABS_NZ = 0.7  # |n_z| below this (in the target frame): a non-horizontal surface
NORMAL_AGREEMENT_COS = math.cos(math.radians(30.0))
VISIBILITY_BIN_DEG = 1.0  # the target's range image: bins of this size in azimuth and elevation
VISIBILITY_MAX_DILATION = 6  # a near voxel covers up to this many bins each side of its own
# An object that moved leaves a dense cluster of violations (a car side at 0.3 m voxels: tens of points); a few
# scattered points are not set aside, they count as before.
OBJECT_MIN_POINTS = 8
# Objects that moved are a small part of what two scans of one place share; when object-sized clusters hold more
# than this of the visible structure, nothing is set aside (two unrelated scenes of boxes and poles can put most of
# their violations in a few box-sized clusters: test_unrelated_scenes_are_rejected_by_fpfh).
OBJECT_MAX_FRACTION = 0.2
# ... and only a well-observed overlap sets anything aside: with few visible structure points one object is most
# of the evidence. Both constants were chosen on the calibration splits of docs/ACCEPTANCE.md.
OBJECT_MIN_VISIBLE_POINTS = 500
# An object stands on the ground: its bottom within this of the lowest ground point within the pad around it.
OBJECT_MAX_LIFT_M = 1.0
OBJECT_GROUND_PAD_M = 2.0

_NAN = float("nan")


@dataclass
class Evidence:
    """What a registration result says about itself (see the module docstring). NaN = not produced."""

    backend: str = ""
    source_points: int = 0
    overlap: float = _NAN
    overlap_rmse: float = _NAN
    structure_points: int = 0
    structure_overlap: float = _NAN
    normal_agreement: float = _NAN
    visible_structure_points: int = 0
    visible_structure_overlap: float = _NAN
    free_space_violation: float = _NAN
    free_space_violation_all: float = _NAN
    object_clusters: int = 0
    coarse_inliers: int = 0
    coarse_inlier_ratio: float = _NAN
    fine_inliers: int = 0
    fine_inlier_ratio: float = _NAN
    coarse_final_deg: float = _NAN
    coarse_final_m: float = _NAN
    inlier_overlap_score: float = _NAN
    inlier_saliency: float = _NAN

    def as_dict(self) -> dict:
        return {k: (round(v, 6) if isinstance(v, float) and math.isfinite(v) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict) -> "Evidence":
        fields = cls.__dataclass_fields__
        return cls(**{k: (_NAN if v is None and fields[k].type == "float" else v)
                      for k, v in data.items() if k in fields})


@dataclass
class Alignment:
    """The geometric part of the evidence and the arrays the degeneracy check reuses."""

    overlap_mask: np.ndarray  # (N,) bool: source point within the gate
    nn: np.ndarray  # (N,) index of the nearest target point (len(target) where outside the gate)
    dist: np.ndarray  # (N,) distance (inf outside the gate)
    overlap: float
    overlap_rmse: float
    structure_points: int
    structure_overlap: float
    normal_agreement: float
    visible_structure_points: int = 0
    visible_structure_overlap: float = _NAN
    free_space_violation: float = _NAN
    free_space_violation_all: float = _NAN  # before the object-sized clusters are set aside
    object_clusters: int = 0


def _bins(xyz: np.ndarray, bin_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(azimuth bin, elevation bin, range) of points seen from the origin, and the number of azimuth bins."""
    r = np.linalg.norm(xyz, axis=1)
    n_az = int(round(2.0 * np.pi / bin_rad))
    az = np.floor((np.arctan2(xyz[:, 1], xyz[:, 0]) + np.pi) / bin_rad).astype(np.int64) % n_az
    el = np.floor((np.arcsin(np.clip(xyz[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0)) + 0.5 * np.pi)
                  / bin_rad).astype(np.int64)
    return az, el, r, n_az


def visibility(target: np.ndarray, warped: np.ndarray, gate: float,
               bin_deg: float = VISIBILITY_BIN_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Which aligned source points the target's sensor could have seen, and which of them it saw through.

    The target is a scan from its sensor at the origin: its first return per direction (a range image of
    ``bin_deg`` bins, each voxel spread over the bins its ``gate / 2`` radius covers, at most
    ``VISIBILITY_MAX_DILATION`` each side) bounds the space it saw as empty. A source point is *visible* when its
    bin holds a return that is not nearer than the point by more than a tolerance (the gate plus the bin's width at
    that range): otherwise it lies outside the target's view, behind what the target saw, or where the target had
    no return. A visible point in front of the first return by more than the tolerance is a *violation* when a
    target ray went there: the nearest target return in direction lies within its own ``gate / 2`` footprint of
    the point's direction and beyond the point by the tolerance. The bins alone over-reach (a return spreads over
    at least one whole bin each side, up to 2 deg at a bin's corner): with a non-repetitive pattern (Livox) the
    nearest ray of a far wall may be 1-2 deg away, past a thin pole or trunk the source saw, and such points
    refused right poses of Livox-protocol pairs (docs/ACCEPTANCE.md: the worst right result 0.056 -> 0.012). Points
    nearer the sensor than the range at which a voxel spans the dilation limit are never visible: there the range
    image has holes between the voxels, where a farther return would stand in for the near surface.

    target (M, 3), warped (N, 3): target frame, metres. Returns ((N,) visible, (N,) violation) bool masks.
    """
    bin_rad = np.radians(bin_deg)
    n = len(warped)
    if not len(target) or not n:
        return np.zeros(n, bool), np.zeros(n, bool)
    az, el, r, n_az = _bins(np.asarray(target, dtype=np.float64), bin_rad)
    n_el = int(np.ceil(np.pi / bin_rad)) + 1
    first = np.full(n_az * n_el, np.inf)
    spread = np.minimum(np.ceil(0.5 * gate / np.maximum(r, 1e-9) / bin_rad), VISIBILITY_MAX_DILATION).astype(int)
    for s in np.unique(spread):  # each voxel fills the (2s + 1)^2 bins around its own, one batch per s
        pick = spread == s
        d = np.arange(-s, s + 1)
        e = el[pick][:, None] + np.repeat(d, len(d))[None]
        a = (az[pick][:, None] + np.tile(d, len(d))[None]) % n_az
        ok = (e >= 0) & (e < n_el)
        np.minimum.at(first, (a * n_el + e)[ok], np.broadcast_to(r[pick][:, None], e.shape)[ok])
    warped = np.asarray(warped, dtype=np.float64)
    paz, pel, pr, _ = _bins(warped, bin_rad)
    seen = first[paz * n_el + np.clip(pel, 0, n_el - 1)]
    tolerance = gate + pr * bin_rad
    too_near = pr < 0.5 * gate / (VISIBILITY_MAX_DILATION * bin_rad)
    visible = np.isfinite(seen) & (pr <= seen + tolerance) & ~too_near
    through = visible & (pr < seen - tolerance)
    if through.any():  # confirmed by the nearest target ray (unit vectors: chord = 2 sin(angle / 2))
        target = np.asarray(target, dtype=np.float64)
        rays = target / np.maximum(r, 1e-9)[:, None]
        idx = np.flatnonzero(through)
        chord, j = cKDTree(rays).query(warped[idx] / np.maximum(pr[idx], 1e-9)[:, None])
        angle = 2.0 * np.arcsin(np.clip(0.5 * chord, 0.0, 1.0))
        through[idx] = (angle <= 0.5 * gate / np.maximum(r[j], 1e-9)) & (r[j] > pr[idx] + tolerance[idx])
    return visible, through


@dataclass(frozen=True)
class ObjectSize:
    """The largest thing that may have moved between two scans: a cluster of free-space violations no larger
    than this (a car, a van, a cyclist, a pedestrian) is set aside as an object that moved (``max_extent_m`` 0:
    none is)."""

    max_extent_m: float = 0.0  # horizontal extent (the larger side of its box in x-y) [m]
    max_height_m: float = 0.0  # vertical extent [m]

    @classmethod
    def of(cls, config, with_prior: bool = False) -> "ObjectSize":
        """``config.acceptance``'s object size; none for calls with a prior (odometry's): there the motion model
        bridges a refusal, and a re-localisation across a 2 s hole slid 2.7 m along a street of parked cars passed
        with six car-sized clusters set aside (a static world: nothing had moved)."""
        if with_prior:
            return cls()
        return cls(config.acceptance.object_max_extent_m, config.acceptance.object_max_height_m)


def object_clusters(points: np.ndarray, violating: np.ndarray, link_m: float, size: ObjectSize,
                    ground: np.ndarray) -> tuple[np.ndarray, int]:
    """Which violations belong to object-sized objects of the source, and how many such objects.

    The violations are clustered (points within ``link_m`` of each other); a cluster is an object that moved when
    it has at least ``OBJECT_MIN_POINTS`` points, is no wider than ``size.max_extent_m`` and the source's structure
    over its footprint, grown up and down from the cluster without a gap of more than ``link_m / 2`` (one gate: a
    pole's points are a voxel apart, a car under a tree's canopy has a gap below it), is no taller than
    ``size.max_height_m``: the target may have seen through only the lower part of a pole or a trunk. Where the source saw a car that had left when the target scanned, the car lies
    in space the target saw through: an object no wider and no taller than a vehicle. A wrong pose puts walls,
    poles and trees there: long or tall objects, whose violations count. And what moves stands on the ground:
    the object's bottom must lie within ``OBJECT_MAX_LIFT_M`` of the source's ground under and around it (a piece
    of facade 6 m up that a wrong pose slid into seen-through space is not a car).

    points: (N, 3) the source's structure points in the target frame; violating: (K,) indices into them; ground:
    (G, 3) the source's other (horizontal-surface) points in the target frame.
    Returns ((K,) bool: set aside, count of objects set aside)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    k = len(violating)
    moved = np.zeros(k, bool)
    if not k or size.max_extent_m <= 0.0:
        return moved, 0
    v = points[violating]
    pairs = cKDTree(v).query_pairs(link_m, output_type="ndarray")
    n, labels = connected_components(coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(k, k)),
                                     directed=False)
    count = 0
    for c in np.flatnonzero(np.bincount(labels, minlength=n) >= OBJECT_MIN_POINTS):
        member = labels == c
        lo, hi = v[member, :2].min(axis=0), v[member, :2].max(axis=0)
        if np.max(hi - lo) > size.max_extent_m:
            continue
        pad = 0.5 * link_m
        over = np.all((points[:, :2] >= lo - pad) & (points[:, :2] <= hi + pad), axis=1)
        bottom, top = _column(np.sort(points[over, 2]), v[member, 2].min(), v[member, 2].max(), pad)
        around = np.all((ground[:, :2] >= lo - OBJECT_GROUND_PAD_M) & (ground[:, :2] <= hi + OBJECT_GROUND_PAD_M),
                        axis=1)
        if not around.any() or bottom - ground[around, 2].min() > OBJECT_MAX_LIFT_M:
            continue
        if top - bottom <= size.max_height_m:
            moved |= member
            count += 1
    return moved, count


def _column(z: np.ndarray, bottom: float, top: float, link_m: float) -> tuple[float, float]:
    """The contiguous vertical extent of an object: from [bottom, top], grown through the sorted heights ``z`` of
    the structure over its footprint while no gap exceeds ``link_m``."""
    for h in z[z > top]:
        if h - top > link_m:
            break
        top = h
    for h in z[z < bottom][::-1]:
        if bottom - h > link_m:
            break
        bottom = h
    return float(bottom), float(top)


def alignment_evidence(tree, warped: np.ndarray, gate: float, target_normals: np.ndarray,
                       source_normals: np.ndarray | None, R: np.ndarray, workers: int = 1,
                       objects: ObjectSize = ObjectSize()) -> Alignment:
    """Overlap figures of an alignment.

    tree: cKDTree of the (M, 3) target points (a scan in its sensor frame: :func:`visibility` reads the sensor at
    the origin); warped: (N, 3) source points already in the target frame; gate [m]; target_normals (M, 3);
    source_normals (N, 3) in the source frame (None: structure, normal and visibility figures NaN); R (3, 3) the
    rotation of the alignment (turns source normals into the target frame); objects: the size of what may have
    moved (:func:`object_clusters`, linked at two gates): ``free_space_violation`` leaves such clusters out
    (none when together they hold more than ``OBJECT_MAX_FRACTION`` of the visible structure points, or when
    fewer than ``OBJECT_MIN_VISIBLE_POINTS`` are visible),
    ``free_space_violation_all`` counts every violation.
    """
    n = len(warped)
    dist, nn = tree.query(warped, distance_upper_bound=gate, workers=workers)
    inside = np.isfinite(dist)
    overlap = float(inside.mean()) if n else 0.0
    rmse = float(np.sqrt(np.mean(dist[inside] ** 2))) if inside.any() else _NAN
    structure_points, structure_overlap, agreement = 0, _NAN, _NAN
    visible_points, visible_overlap, violation, violation_all, clusters = 0, _NAN, _NAN, _NAN, 0
    if source_normals is not None and n:
        rotated = np.asarray(source_normals) @ np.asarray(R).T
        structure = np.abs(rotated[:, 2]) < STRUCTURE_MAX_ABS_NZ
        structure_points = int(structure.sum())
        structure_overlap = float(inside[structure].mean()) if structure_points else 0.0
        if inside.any():
            cos = np.abs(np.einsum("ij,ij->i", rotated[inside], target_normals[nn[inside]]))
            agreement = float(np.mean(cos > NORMAL_AGREEMENT_COS))
        visible, through = visibility(tree.data, warped, gate)
        visible_structure = visible & structure
        visible_points = int(visible_structure.sum())
        if visible_points:
            visible_overlap = float(inside[visible_structure].mean())
            structure_idx = np.flatnonzero(structure)
            violating = np.flatnonzero((through & visible_structure)[structure_idx])
            moved, clusters = object_clusters(warped[structure_idx], violating, 2.0 * gate, objects,
                                              warped[~structure])
            if moved.sum() > OBJECT_MAX_FRACTION * visible_points or visible_points < OBJECT_MIN_VISIBLE_POINTS:
                moved, clusters = np.zeros_like(moved), 0
            violation_all = len(violating) / visible_points
            violation = float(len(violating) - moved.sum()) / visible_points
    return Alignment(inside, nn, dist, overlap, rmse, structure_points, structure_overlap, agreement,
                     visible_points, visible_overlap, violation, violation_all, clusters)


def transform_change(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation m) of inv(T_a) @ T_b: how far T_b departs from T_a."""
    delta = invert(np.asarray(T_a, dtype=np.float64)) @ np.asarray(T_b, dtype=np.float64)
    return float(rotation_angle_deg(delta[:3, :3])), float(np.linalg.norm(delta[:3, 3]))


# (evidence field, kind, label): kind "min" fails below the threshold, "max" above it. Order = order of the tests
# (the geometry of the alignment first: it is what the calibration found to separate right from wrong poses).
TESTS: tuple[tuple[str, str, str], ...] = (
    ("structure_overlap", "min", "structure overlap"),
    ("visible_structure_overlap", "min", "visible structure overlap"),
    ("free_space_violation", "max", "free-space violation"),
    ("normal_agreement", "min", "normal agreement"),
    ("overlap", "min", "overlap"),
    ("overlap_rmse", "max", "overlap RMSE"),
    ("coarse_inliers", "min", "coarse inliers"),
    ("coarse_inlier_ratio", "min", "coarse inlier ratio"),
    ("fine_inlier_ratio", "min", "fine inlier ratio"),
    ("coarse_final_deg", "max", "coarse-to-final rotation"),
    ("coarse_final_m", "max", "coarse-to-final translation"),
    ("inlier_overlap_score", "min", "inlier overlap score"),
)


def thresholds(config, backend: str) -> dict[str, float]:
    """``{evidence field: threshold}`` of ``config.acceptance`` for a backend (0 = test off). Every key of the
    section is read, whichever backend asks."""
    section = config.acceptance
    values = {name: getattr(section, name) for name in type(section).model_fields}
    prefix = f"{backend}_"
    out = {}
    for key, value in values.items():
        if key.startswith(prefix):
            field = key[len(prefix):]
            for suffix_field, kind, _ in TESTS:
                if field in (f"min_{suffix_field}", f"max_{suffix_field}"):
                    out[suffix_field] = float(value)
    return out


def accept(evidence: Evidence, config, backend: str | None = None, with_prior: bool = False) -> str:
    """'' when the evidence passes every enabled test of ``config.acceptance``, else the first failed test, e.g.
    ``"acceptance: overlap 0.08 < 0.25"``. ``backend`` defaults to ``evidence.backend``. ``with_prior``: the call
    had an initial guess (odometry), whose free-space test uses ``with_prior_max_free_space_violation``."""
    section = config.acceptance
    limits = thresholds(config, backend or evidence.backend)
    if with_prior:
        limits["free_space_violation"] = float(section.with_prior_max_free_space_violation)
    if not section.enabled:
        return ""
    for field, kind, label in TESTS:
        limit = limits.get(field, 0.0)
        value = float(getattr(evidence, field))
        if not limit or not math.isfinite(value):
            continue
        if kind == "min" and value < limit:
            return f"acceptance: {label} {_fmt(value)} < {_fmt(limit)}"
        if kind == "max" and value > limit:
            return f"acceptance: {label} {_fmt(value)} > {_fmt(limit)}"
    return ""


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) >= 1 else f"{x:.3g}"
