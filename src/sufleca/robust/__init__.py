"""Robust estimation: the 9D RANSAC with a final weighted refit (docs/method.md step 8)."""

from .ransac import RansacResult, ransac_9d

__all__ = ["RansacResult", "ransac_9d"]
