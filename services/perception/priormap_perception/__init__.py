"""priormap_perception package."""
