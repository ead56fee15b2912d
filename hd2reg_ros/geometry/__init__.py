"""Geometry core: SE(3) conventions, subsampling, neighbours, rigid alignment (numpy, float64)."""
