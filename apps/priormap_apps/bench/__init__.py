"""Benchmarks of each part (`priormap bench <part>`).

The map-tile service, the map builder, the model, the data layer and the world generator.
"""
