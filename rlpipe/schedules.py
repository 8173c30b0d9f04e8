"""Schedules of a value over a run."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal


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


@dataclass(frozen=True)
class LearningRate:
    """A run's learning rate: ``lr`` on ``schedule`` (``learning_rate``) over ``total_frames``,
    times ``at_goal`` once an evaluation has returned ``drop_at`` (None: never). Called with the
    frames so far and the best evaluation return so far."""

    lr: float
    total_frames: int
    schedule: str = "constant"
    cooldown: float = 0.25
    drop_at: float | None = None
    at_goal: float = 1.0

    @classmethod
    def of(cls, cfg: Any) -> LearningRate:
        """The schedule a recipe's options describe: ``--lr``, ``--total-frames``,
        ``--lr-schedule`` and ``--lr-cooldown``, ``--lr-drop-at`` and ``--lr-at-goal`` where
        the recipe has them."""
        return cls(
            lr=cfg.lr,
            total_frames=cfg.total_frames,
            schedule=getattr(cfg, "lr_schedule", None) or "constant",
            cooldown=getattr(cfg, "lr_cooldown", 0.25),
            drop_at=getattr(cfg, "lr_drop_at", None),
            at_goal=getattr(cfg, "lr_at_goal", None) or 1.0,
        )

    def __call__(self, frames: int, best_return: float = -math.inf) -> float:
        lr = learning_rate(self.schedule, self.lr, frames / self.total_frames, self.cooldown)
        if self.drop_at is not None and best_return >= self.drop_at:
            return lr * self.at_goal
        return lr


UNITS = ("frames", "updates")


@dataclass(frozen=True)
class Schedule:
    """A value over a run, for a loss term's weight: ``start`` moved linearly to ``end`` over
    the first ``length`` frames (``unit="updates"``: updates), then ``end``; times ``scale``
    (which ``*`` by a number and ``-`` change, so ``-0.5 * schedule`` is a schedule). Called
    with the frames and updates so far."""

    start: float
    end: float
    length: int
    unit: Literal["frames", "updates"] = "frames"
    scale: float = 1.0

    def __post_init__(self) -> None:
        if self.unit not in UNITS:
            raise ValueError(f"unit must be one of {', '.join(UNITS)}, got {self.unit!r}")
        if not isinstance(self.length, int) or self.length < 1:
            raise ValueError(f"length must be an int >= 1 ({self.unit}), got {self.length!r}")

    def __call__(self, frames: int = 0, updates: int = 0) -> float:
        done = frames if self.unit == "frames" else updates
        return self.scale * linear(self.start, self.end, done / self.length)

    def __mul__(self, factor: Any) -> Schedule:
        if isinstance(factor, bool) or not isinstance(factor, int | float):
            return NotImplemented
        return dataclasses.replace(self, scale=self.scale * factor)

    __rmul__ = __mul__

    def __truediv__(self, factor: float) -> Schedule:
        return self * (1.0 / float(factor))

    def __neg__(self) -> Schedule:
        return self * -1.0

    def __str__(self) -> str:
        scale = "" if self.scale == 1.0 else f"{self.scale:g} * "
        return f"{scale}{self.start:g}->{self.end:g} over {self.length} {self.unit}"
