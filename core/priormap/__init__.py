"""The priormap kernel: what every layer may import.

Geometry, the map format and tile keys, retrieval and compaction, the wire codecs and stubs, transport
and REST helpers, local processes and their CPU share (`cpus`), errors, typing, and the data layer
(`data/`). It imports no other priormap package (the import-linter contracts in `pyproject.toml` check it).
"""

__version__ = "0.1.0"
