"""priormap_client package."""
