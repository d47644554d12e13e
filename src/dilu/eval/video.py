"""Episode videos: RGB frames written to an mp4 or gif file.

Frames come from `HighwayEnvironment.take_frames` (one per decision, or every
simulation step with ``record_substeps=True``) or from ``render()`` calls.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dilu.errors import ConfigError, MissingDependencyError

__all__ = ["VIDEO_SUFFIXES", "write_video"]

VIDEO_SUFFIXES: tuple[str, ...] = (".mp4", ".gif")
"""File suffixes `write_video` understands."""


def _checked_frames(frames: Sequence[np.ndarray]) -> list[np.ndarray]:
    if len(frames) == 0:
        raise ConfigError("write_video needs at least one frame; got an empty sequence")
    out: list[np.ndarray] = []
    shape: tuple[int, ...] | None = None
    for i, frame in enumerate(frames):
        a = np.asarray(frame)
        if a.ndim != 3 or a.shape[2] not in (3, 4) or a.shape[0] == 0 or a.shape[1] == 0:
            raise ConfigError(
                f"frame {i} has shape {a.shape}; frames must be RGB(A) arrays "
                "of shape (H, W, 3) or (H, W, 4)"
            )
        if a.dtype != np.uint8:
            raise ConfigError(
                f"frame {i} has dtype {a.dtype}; "
                "frames must be uint8 (0-255), as env.render() returns"
            )
        a = a[:, :, :3]
        if shape is None:
            shape = a.shape
        elif a.shape != shape:
            raise ConfigError(
                f"frame {i} has shape {a.shape} but frame 0 has {shape}; all frames must match"
            )
        out.append(a)
    return out


def _even(frame: np.ndarray) -> np.ndarray:
    # H.264 in yuv420p needs even sides; pad one black row or column where needed.
    h, w = frame.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return frame
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)))


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: int = 15) -> Path:
    """Write frames to a video file, its format chosen by the suffix.

    ``.mp4`` gives H.264 through imageio's ffmpeg plugin (odd frame sizes are
    padded by one black row or column); ``.gif`` gives a looping GIF, whose frame
    time is rounded to GIF's 10 ms steps. Missing parent folders are created.

    Args:
        frames: RGB (or RGBA, alpha dropped) uint8 arrays of one shape (H, W, 3).
        path: the output file; its suffix must be one of `VIDEO_SUFFIXES`.
        fps: frames per second; 1 plays decision frames in real time, 15 plays
            substep frames of the protocol's 15 Hz simulation in real time.

    Returns:
        The path written.

    Raises:
        ConfigError: no frames, mismatched or malformed frames, a bad ``fps`` or
            an unknown suffix.
        MissingDependencyError: imageio (or, for mp4, imageio-ffmpeg) is not installed.
    """
    out = Path(path)
    suffix = out.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ConfigError(
            f"cannot write video to {str(out)!r}: "
            f"use a name ending in {' or '.join(VIDEO_SUFFIXES)}"
        )
    if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
        raise ConfigError(f"fps must be a positive int, got {fps!r}")
    checked = _checked_frames(frames)
    try:
        import imageio.v3 as iio
    except ImportError as exc:
        raise MissingDependencyError("imageio", "video", "Writing episode videos") from exc
    out.parent.mkdir(parents=True, exist_ok=True)
    kwargs: dict[str, Any]
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401 - the FFMPEG plugin needs its binary
        except ImportError as exc:
            raise MissingDependencyError("imageio-ffmpeg", "video", "Writing mp4 video") from exc
        kwargs = {"plugin": "FFMPEG", "fps": fps, "macro_block_size": 1}
        checked = [_even(f) for f in checked]
    else:
        kwargs = {"plugin": "pillow", "duration": 1000.0 / fps, "loop": 0}
    iio.imwrite(out, np.stack(checked), extension=suffix, **kwargs)
    return out
