"""Schedules of a value over a run."""

from __future__ import annotations


def linear(start: float, end: float, fraction: float) -> float:
    """``start`` moved linearly to ``end`` as ``fraction`` goes from 0 to 1 (clamped)."""
    return start + (end - start) * min(max(fraction, 0.0), 1.0)


def cooldown(start: float, fraction: float, length: float) -> float:
    """``start`` until the last ``length`` of the run (``fraction`` of it done), then linearly
    to 0 at its end: the final policy keeps what the run reached."""
    remaining = max(0.0, 1.0 - fraction)
    return start * min(1.0, remaining / length)
