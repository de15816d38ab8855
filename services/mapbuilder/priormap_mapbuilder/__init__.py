"""Map builder: camera drives in, prior-map layers out (reconstruction, masking, features, voxels, tiles)."""

BUILDER_VERSION = "priormap-mapbuilder/2"
"""Recorded in every traversal; /2 added the multi-view consistency check."""
