"""Probes: fast checks that a head learns from its input, on fresh synthetic samples (`priormap probe`)."""
