"""Frames to a file: a ``.gif`` through Pillow (installed with matplotlib), an ``.mp4`` through
imageio and its ffmpeg plugin (``pip install 'rlpipe[video]'``), or a ``.png`` strip of a few
frames evenly spaced over the episode, side by side (a still for a page)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

FORMATS = (".gif", ".mp4", ".png")
STRIP_FRAMES = 5
"""Frames in a ``.png`` strip: the first, the last, and three evenly spaced between."""


class VideoUnavailable(RuntimeError):
    """The library that writes this video format is not installed."""


def check_video_path(path: Path) -> None:
    """A ValueError unless ``path`` ends in one of ``FORMATS``."""
    if path.suffix.lower() not in FORMATS:
        raise ValueError(
            f"video file {str(path)!r}: unknown format {path.suffix or '(no suffix)'!r}; "
            f"accepted: {', '.join(FORMATS)}"
        )


GIF_MAX_FPS = 50.0
"""GIF frame delays are whole hundredths of a second, and viewers slow delays under 20 ms down."""


def write_video(frames: Sequence[np.ndarray], path: Path, *, fps: float) -> tuple[int, float]:
    """Write ``frames`` (each ``[height, width, 3]`` uint8, all one size) to ``path`` to play at
    ``fps`` frames per second. A GIF keeps every k-th frame where ``fps`` exceeds
    ``GIF_MAX_FPS``, so that it still plays at the same speed; a PNG holds ``STRIP_FRAMES`` of
    them side by side. Returns the frames written and their rate."""
    check_video_path(path)
    if not frames:
        raise ValueError("no frames to write")
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    shapes = {f.shape for f in frames}
    if len(shapes) != 1 or len(next(iter(shapes))) != 3 or next(iter(shapes))[-1] != 3:
        raise ValueError(f"frames must all be [height, width, 3] of one size, got {shapes}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".png":
        from PIL import Image

        count = min(STRIP_FRAMES, len(frames))
        picked = [frames[round(i * (len(frames) - 1) / max(1, count - 1))] for i in range(count)]
        Image.fromarray(np.concatenate(picked, axis=1).astype(np.uint8)).save(path)
        return count, fps
    if path.suffix.lower() == ".gif":
        from PIL import Image

        step = max(1, math.ceil(fps / GIF_MAX_FPS - 1e-9))
        images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames[::step]]
        images[0].save(
            path,
            save_all=True,
            append_images=images[1:],
            duration=round(1000 * step / fps),
            loop=0,
        )
        return len(images), fps / step
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        raise VideoUnavailable(
            "writing .mp4 needs imageio and imageio-ffmpeg: pip install 'rlpipe[video]' "
            "(or write a .gif, which needs nothing more)"
        ) from None
    imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
    return len(frames), fps
