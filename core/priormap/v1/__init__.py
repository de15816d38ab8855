"""Generated protobuf/gRPC stubs of proto/priormap/v1 (do not edit; run make stubs)."""
