"""priormap_maptile package."""
