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


SCHEDULES: tuple[str, ...] = ("constant", "linear", "cooldown")
"""The learning-rate schedules of every recipe's ``--lr-schedule``."""


def learning_rate(schedule: str, lr: float, fraction: float, cooldown_length: float) -> float:
    """``lr`` after ``fraction`` of the run's frames: ``constant``; ``linear`` to 0 at the end
    (Mnih et al. 2016); ``cooldown``, constant, then linearly to 0 over the last
    ``cooldown_length`` of the run."""
    if schedule == "linear":
        return linear(lr, 0.0, fraction)
    if schedule == "cooldown":
        return cooldown(lr, fraction, cooldown_length)
    if schedule == "constant":
        return lr
    raise ValueError(f"schedule must be one of {', '.join(SCHEDULES)}, got {schedule!r}")
