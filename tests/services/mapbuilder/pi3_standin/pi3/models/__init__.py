"""Stand-in models."""
