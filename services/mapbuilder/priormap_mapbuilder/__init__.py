"""Map builder: camera drives in, prior-map layers out (reconstruction, masking, features, voxels, tiles)."""

BUILDER_VERSION = "priormap-mapbuilder/1"
