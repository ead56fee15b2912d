"""Synthetic LiDAR world with exact ground truth: procedural scenes (``scene``), spinning-LiDAR models
(``sensor``), roads and drives (``trajectory``), and the seeded world + KITTI-layout generator (``world``); opt-in:
moving actors (``actors``) with per-point labels (``labels``), rough terrain (``terrain``).

Frames: world x, y horizontal, z up; sensor x forward, y left, z up. All randomness comes from an explicit
``numpy.random.Generator``.
"""
