"""Map builder: camera drives in, prior-map layers out (reconstruction, masking, features, voxels, tiles).

It may import the kernel and the vehicle SDK (layers are written through the map-tile gRPC API).
"""

BUILDER_VERSION = "priormap-mapbuilder/3"
"""Recorded in every traversal; /2 added the multi-view consistency check, /3 a margin around masked
dynamic objects."""
