"""The map-tile service: the sole owner of the tiled prior map (zarr, local or S3).

`service.MapTileService` is the one service object (catalog, writes, reads, compaction) under thin
transports: gRPC, REST, Zenoh and Arrow Flight. It may import the kernel and the vehicle SDK.
"""
