"""priormap_mapbuilder package."""
