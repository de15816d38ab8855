"""The `priormap` command line."""
