"""Helpers shared by the tests: processes, servers, certificates and the paths of the fixtures."""

from pathlib import Path

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
"""Real files the tests read (tests/fixtures/av2 holds an AV2 log and its map)."""
