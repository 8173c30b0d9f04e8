"""Schedules of a value over a run."""

from __future__ import annotations


def linear(start: float, end: float, fraction: float) -> float:
    """``start`` moved linearly to ``end`` as ``fraction`` goes from 0 to 1 (clamped)."""
    return start + (end - start) * min(max(fraction, 0.0), 1.0)
