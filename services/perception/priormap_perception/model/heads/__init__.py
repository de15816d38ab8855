"""Sparse heads: 3D boxes and map polylines (SparseDrive)."""
