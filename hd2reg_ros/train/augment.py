"""Training augmentation of a point-cloud pair: the network's inputs only, never the ground truth.

Contract (the KITTI reference's, used here for every dataset): a :class:`~.pair_sample.PairSample` carries the
un-augmented voxelised clouds ``src``/``tgt`` with the exact ``T_tgt_src`` for *them*, and the augmented copies
``src_input``/``tgt_input`` the network sees, row for row in the same order. The loss (correspondences, distances,
rings) is computed on the raw clouds with the raw GT, so nothing here updates ``T_tgt_src``: the random rotation,
common scale and per-cloud shifts are nuisances the network must learn to be invariant to (descriptors, overlap and
saliency of point k depend on the geometry around it, not on how the whole cloud was rotated or moved). The
3DMatch reference instead updates the GT and computes the loss on the rotated clouds; with rigid-invariant loss
geometry the two are equivalent, except that here the jitter noise does not reach the loss.

Order of operations (Predator's ``datasets/kitti.py``): per-point noise, rotation of one cloud, common scale,
independent shifts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

RotationMode = Literal["z", "full", "none"]
RotateWhich = Literal["either", "src", "tgt", "both"]


@dataclass(frozen=True)
class AugmentConfig:
    """Random perturbations of the network inputs of a pair (frozen, so a shared default is safe).

    Attributes:
        rotation: ``'z'`` yaw about the sensor's z axis (upright LiDAR), ``'full'`` any 3-D rotation, ``'none'``.
        max_angle_deg: the rotation angle is uniform in [0, max_angle_deg] (``'z'``: signed, about +z); for
            ``'full'`` with max_angle_deg >= 180 the rotation is uniform on SO(3) instead.
        noise_sigma: half-width in metres of the per-coordinate uniform jitter U[-noise_sigma, noise_sigma]
            (a uniform half-width, as the reference's ``(rand - 0.5) * augment_noise``, despite the name).
        scale_range: (low, high) of one common scale factor for both clouds, or None for no scaling.
        shift_max: half-width in metres of an independent uniform translation per cloud (0 = none).
        rotate_which: which cloud is rotated: ``'either'`` (src or tgt with probability 1/2, the reference),
            ``'src'``, ``'tgt'`` or ``'both'`` (independent rotations).
    """

    rotation: RotationMode = "z"
    max_angle_deg: float = 360.0
    noise_sigma: float = 0.0
    scale_range: tuple[float, float] | None = None
    shift_max: float = 0.0
    rotate_which: RotateWhich = "either"

    def __post_init__(self) -> None:
        if self.rotation not in ("z", "full", "none"):
            raise ValueError(f"rotation must be 'z', 'full' or 'none', got {self.rotation!r}")
        if self.rotate_which not in ("either", "src", "tgt", "both"):
            raise ValueError(f"rotate_which must be 'either', 'src', 'tgt' or 'both', got {self.rotate_which!r}")
        if not self.max_angle_deg >= 0.0 or self.noise_sigma < 0.0 or self.shift_max < 0.0:
            raise ValueError("max_angle_deg, noise_sigma and shift_max must be >= 0")
        if self.scale_range is not None:
            low, high = self.scale_range
            if not 0.0 < low <= high:
                raise ValueError(f"scale_range must satisfy 0 < low <= high, got {self.scale_range}")

    @classmethod
    def for_lidar(cls, voxel: float = 0.3) -> AugmentConfig:
        """Outdoor LiDAR values for a ``voxel``-metre layer 0 (noise scales with the voxel; 0.3 m: ±1.5 cm).

        - Yaw only, any angle: a vehicle LiDAR is mounted upright and the vehicle turns about z; the
          reference's full rotation would also teach invariance to upside-down scans, which never occur and cost
          descriptor capacity (gravity is a free cue).
        - Noise ±1.5 cm = 5 % of the voxel (the reference's ±0.5 cm is below the synthetic 2 cm range noise,
          so it would add nothing).
        - Common scale 0.95-1.05 instead of 0.8-1.2: LiDAR ranges are metric, so a mild scale covers calibration
          and voxel-phase effects without training invariance to 20 % size changes that real scans never show.
        - Independent shifts ±2 m per cloud (the reference's), so nothing keys on absolute coordinates.
        """
        return cls(rotation="z", max_angle_deg=360.0, noise_sigma=0.015 * voxel / 0.3, scale_range=(0.95, 1.05),
                   shift_max=2.0, rotate_which="either")

    @classmethod
    def for_indoor(cls, voxel: float = 0.025) -> AugmentConfig:
        """3DMatch values (the HD2Reg / Predator 3DMatch training): full rotation of src or tgt, noise ±0.0025 m at
        a 0.025 m voxel, no scale or shift.

        The full rotation is uniform on SO(3) (the reference's Euler 'zyx' with three U[0, 2π) angles is not
        uniform, but covers the same set).
        """
        return cls(rotation="full", max_angle_deg=360.0, noise_sigma=0.0025 * voxel / 0.025, scale_range=None,
                   shift_max=0.0, rotate_which="either")


def random_rotation(rng: np.random.Generator, mode: RotationMode, max_angle_deg: float) -> np.ndarray:
    """One (3, 3) float64 rotation drawn as :class:`AugmentConfig` describes (identity for ``'none'``)."""
    if mode == "none" or max_angle_deg == 0.0:
        return np.eye(3)
    if mode == "z":
        angle = np.radians(rng.uniform(-max_angle_deg, max_angle_deg))
        c, s = np.cos(angle), np.sin(angle)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    if max_angle_deg >= 180.0:
        # A normalised 4-D Gaussian is a uniform unit quaternion (independent of scipy's RNG keyword changes).
        return Rotation.from_quat(rng.normal(size=4)).as_matrix()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * np.radians(rng.uniform(0.0, max_angle_deg))).as_matrix()


def augment_pair(src: np.ndarray, tgt: np.ndarray, rng: np.random.Generator,
                 config: AugmentConfig | None) -> tuple[np.ndarray, np.ndarray]:
    """Augmented network inputs of a pair; the ground truth of ``(src, tgt)`` is deliberately NOT changed.

    Args:
        src: (N, 3) source points, source sensor frame (un-augmented, the loss geometry).
        tgt: (M, 3) target points, target sensor frame.
        rng: the only randomness; the same generator state gives the same output.
        config: the perturbations; None returns float32 copies unchanged.

    Returns:
        ``(src_input (N, 3) float32, tgt_input (M, 3) float32)``, row k of each still the perturbed point k.
        They are in arbitrary rotated / scaled / shifted frames, so ``T_tgt_src`` does not hold between them;
        it holds between ``src`` and ``tgt``, which is where the loss is computed.
    """
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    for name, cloud in (("src", src), ("tgt", tgt)):
        if cloud.ndim != 2 or cloud.shape[1] != 3:
            raise ValueError(f"{name} must be (N, 3), got {cloud.shape}")
    if config is None:
        return src.astype(np.float32), tgt.astype(np.float32)
    # Draw in a fixed order whatever the config, so switching one option off leaves the others' draws intact.
    noise_src = rng.uniform(-1.0, 1.0, size=src.shape) * config.noise_sigma
    noise_tgt = rng.uniform(-1.0, 1.0, size=tgt.shape) * config.noise_sigma
    R_src = random_rotation(rng, config.rotation, config.max_angle_deg)
    R_tgt = random_rotation(rng, config.rotation, config.max_angle_deg)
    pick_src = rng.random() < 0.5
    scale = rng.uniform(*config.scale_range) if config.scale_range is not None else 1.0
    shift_src = rng.uniform(-1.0, 1.0, size=3) * config.shift_max
    shift_tgt = rng.uniform(-1.0, 1.0, size=3) * config.shift_max

    which = config.rotate_which
    rotate_src = which in ("src", "both") or (which == "either" and pick_src)
    rotate_tgt = which in ("tgt", "both") or (which == "either" and not pick_src)
    src_out = src + noise_src
    tgt_out = tgt + noise_tgt
    if rotate_src:
        src_out = src_out @ R_src.T
    if rotate_tgt:
        tgt_out = tgt_out @ R_tgt.T
    src_out = src_out * scale + shift_src
    tgt_out = tgt_out * scale + shift_tgt
    return src_out.astype(np.float32), tgt_out.astype(np.float32)
