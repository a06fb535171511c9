"""Curation of multi-view registration samples from recordings (no torch needed)."""

__version__ = "0.1.0"
