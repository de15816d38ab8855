"""priormap core library: geometry, the map format, tile keys and the wire codecs shared by all services."""

__version__ = "0.1.0"
