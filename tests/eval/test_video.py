"""write_video: mp4 and gif output, input checks, and the missing-extra error."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from dilu.errors import ConfigError, MissingDependencyError
from dilu.eval.video import write_video

iio = pytest.importorskip("imageio.v3")


def frames(n: int = 6, h: int = 30, w: int = 40) -> list[np.ndarray]:
    out = []
    for i in range(n):
        f = np.zeros((h, w, 3), dtype=np.uint8)
        f[:, : (i + 1) * w // n] = (200, 40, 10)
        out.append(f)
    return out


def test_writes_gif_that_reads_back(tmp_path: Path) -> None:
    path = write_video(frames(), tmp_path / "sub" / "ep.gif", fps=5)
    assert path == tmp_path / "sub" / "ep.gif"
    back = iio.imread(path, index=None)
    assert back.shape == (6, 30, 40, 3)
    assert iio.immeta(path)["duration"] == 200  # ms per frame


def test_writes_mp4_and_pads_odd_sizes(tmp_path: Path) -> None:
    pytest.importorskip("imageio_ffmpeg")
    path = write_video(frames(h=31, w=41), tmp_path / "ep.mp4", fps=10)
    meta = iio.immeta(path, plugin="FFMPEG")
    assert meta["size"] == (42, 32)
    assert meta["fps"] == pytest.approx(10.0)
    assert path.stat().st_size > 0


def test_rgba_frames_drop_alpha(tmp_path: Path) -> None:
    rgba = [np.dstack([f, np.full(f.shape[:2], 255, np.uint8)]) for f in frames()]
    back = iio.imread(write_video(rgba, tmp_path / "a.gif"), index=None)
    assert back.shape[-1] == 3


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        ([], "at least one frame"),
        ([np.zeros((4, 4), np.uint8)], "shape"),
        ([np.zeros((4, 4, 3), np.float32)], "uint8"),
        ([np.zeros((4, 4, 3), np.uint8), np.zeros((4, 6, 3), np.uint8)], "must match"),
    ],
)
def test_bad_frames(tmp_path: Path, bad: list[np.ndarray], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        write_video(bad, tmp_path / "x.gif")


def test_bad_suffix_and_fps(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"\.mp4 or \.gif"):
        write_video(frames(), tmp_path / "x.avi")
    with pytest.raises(ConfigError, match="fps"):
        write_video(frames(), tmp_path / "x.gif", fps=0)


def test_missing_imageio_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "imageio.v3", None)
    with pytest.raises(MissingDependencyError, match=r"dilu\[video\]"):
        write_video(frames(), tmp_path / "x.gif")
    assert not (tmp_path / "x.gif").exists()
