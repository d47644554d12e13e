"""Frames of a recorded episode, made by replaying its seed and actions in highway-env.

highway-env is deterministic: the same setting, seed and actions give the same episode.
`replay_episode` drives a rendering `HighwayEnvironment` through the recorded actions,
keeps one frame per decision, and compares every replayed scene with the recorded one,
so a page can say plainly when the frames do not show what the agent saw (another
highway-env version, a changed setting, a record from another simulator).
"""

from __future__ import annotations

import struct
import threading
import zlib
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from dilu.config import HighwaySetting
from dilu.errors import DiLuError
from dilu.types import Action, Scene, StepRecord

__all__ = [
    "POSITION_TOLERANCE",
    "Replay",
    "ReplayCache",
    "ReplayCheck",
    "encode_png",
    "replay_episode",
]

POSITION_TOLERANCE = 0.01
"""Largest difference (m, m/s) between a recorded and a replayed value that still matches."""


@dataclass(frozen=True)
class ReplayCheck:
    """How the replay compares with the record.

    Attributes:
        matches: every compared decision agrees.
        compared: decisions compared.
        first_mismatch: the first decision that disagrees, if one does.
        detail: what disagrees there, or what was compared, in a sentence.
    """

    matches: bool
    compared: int
    first_mismatch: int | None
    detail: str


@dataclass
class Replay:
    """An episode replayed: a PNG frame per decision (and the final one) and the check.

    Attributes:
        frames: PNG images; ``frames[i]`` shows the road when decision ``i`` was made, the
            last one the road after the last action.
        check: how the replay compares with the record.
    """

    frames: list[bytes] = field(default_factory=list)
    check: ReplayCheck = field(default_factory=lambda: ReplayCheck(False, 0, None, "not replayed"))


def encode_png(rgb: np.ndarray) -> bytes:
    """Encode an RGB image (``(H, W, 3)`` uint8) as PNG bytes, with no imaging library.

    Raises:
        ValueError: the array is not an RGB image.
    """
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or a.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 image, got {a.shape} {a.dtype}")
    a = np.ascontiguousarray(a[:, :, :3])
    height, width = a.shape[:2]
    # Filter type 0 (none) before every row, then one zlib stream.
    raw = np.hstack([np.zeros((height, 1), dtype=np.uint8), a.reshape(height, width * 3)])

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
        + chunk(b"IEND", b"")
    )


def _scene_gap(recorded: Scene, replayed: Scene) -> str | None:
    """What differs between two scenes beyond the tolerance, or ``None``."""
    a, b = recorded.ego, replayed.ego
    if a.lane != b.lane:
        return f"the ego is in lane {b.lane} in the replay but lane {a.lane} in the record"
    for name, x, y in (("x", a.x, b.x), ("y", a.y, b.y), ("speed", a.speed, b.speed)):
        if abs(x - y) > POSITION_TOLERANCE:
            unit = "m/s" if name == "speed" else "m"
            return (
                f"the ego's {name} is {y:.2f} {unit} in the replay but {x:.2f} {unit} in the record"
            )
    recorded_ids = {v.id: v for v in recorded.others}
    replayed_ids = {v.id: v for v in replayed.others}
    if recorded_ids.keys() != replayed_ids.keys():
        return (
            f"{len(replayed_ids)} other vehicles are in range in the replay but "
            f"{len(recorded_ids)} in the record"
        )
    for vid, v in recorded_ids.items():
        w = replayed_ids[vid]
        if abs(v.x - w.x) > POSITION_TOLERANCE or abs(v.y - w.y) > POSITION_TOLERANCE:
            return f"vehicle {vid} is at x {w.x:.2f} m in the replay but {v.x:.2f} m in the record"
    return None


def replay_episode(
    setting: HighwaySetting,
    seed: int,
    actions: Sequence[Action],
    *,
    steps: Sequence[StepRecord] = (),
    speeds: Sequence[float] = (),
    lanes: Sequence[int] = (),
    crashed: bool | None = None,
) -> Replay:
    """Replay ``actions`` from ``seed`` on ``setting`` and compare with what was recorded.

    The comparison uses the recorded scenes (``steps``) when there are any, else the
    ego's recorded speeds and lanes, and finally whether the ego crashed.

    Raises:
        SimulatorError: highway-env could not be created, reset or stepped.
    """
    from dilu.envs.highway import HighwayEnvironment

    frames: list[np.ndarray] = []
    scenes: list[Scene] = []
    replay_crashed = False
    env = HighwayEnvironment(setting, render=True)
    try:
        scenes.append(env.reset(seed=seed))
        frames.extend(env.take_frames())
        for action in actions:
            outcome = env.step(action)
            frames.extend(env.take_frames())
            scenes.append(outcome.scene)
            replay_crashed = replay_crashed or outcome.crashed
            if outcome.done:
                break
    finally:
        env.close()
    check = _compare(scenes, len(actions), steps, speeds, lanes, crashed, replay_crashed)
    return Replay(frames=[encode_png(f) for f in frames], check=check)


def _compare(
    scenes: list[Scene],
    n_actions: int,
    steps: Sequence[StepRecord],
    speeds: Sequence[float],
    lanes: Sequence[int],
    crashed: bool | None,
    replay_crashed: bool,
) -> ReplayCheck:
    if len(scenes) < n_actions:
        return ReplayCheck(
            False,
            len(scenes),
            len(scenes),
            f"the replayed episode ended after {len(scenes) - 1} decisions but the record has "
            f"{n_actions}",
        )
    compared = 0
    for i in range(n_actions):
        gap: str | None = None
        if i < len(steps):
            gap = _scene_gap(steps[i].scene, scenes[i])
        elif i < len(speeds) and i < len(lanes):
            ego = scenes[i].ego
            if ego.lane != lanes[i] or abs(ego.speed - speeds[i]) > POSITION_TOLERANCE:
                gap = (
                    f"the ego drives at {ego.speed:.2f} m/s in lane {ego.lane} in the replay but "
                    f"{speeds[i]:.2f} m/s in lane {lanes[i]} in the record"
                )
        else:
            continue
        compared += 1
        if gap is not None:
            return ReplayCheck(False, compared, i, f"at decision {i}, {gap}")
    if crashed is not None and crashed != replay_crashed:
        said = "crashes" if replay_crashed else "does not crash"
        return ReplayCheck(
            False, compared, n_actions - 1, f"the replayed ego {said}, unlike the record"
        )
    what = "scenes" if steps else "speeds and lanes"
    return ReplayCheck(
        True, compared, None, f"the replay matches the recorded {what} at all {compared} decisions"
    )


class ReplayCache:
    """The last few replays, by episode, made once even when several pages ask at once.

    Args:
        size: how many replays to keep.
    """

    def __init__(self, size: int = 8) -> None:
        self.size = size
        self._items: OrderedDict[str, Replay] = OrderedDict()
        self._lock = threading.Lock()
        self._making: dict[str, threading.Lock] = {}

    def get(self, key: str, make: Callable[[], Replay]) -> Replay:
        """The replay for ``key``, made with ``make`` if it is not kept.

        A failure to replay is kept too, as a replay with no frames that says why.
        """
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            lock = self._making.setdefault(key, threading.Lock())
        with lock:
            with self._lock:
                if key in self._items:
                    return self._items[key]
            try:
                replay = make()
            except DiLuError as exc:
                replay = Replay(
                    frames=[], check=ReplayCheck(False, 0, None, f"could not replay: {exc}")
                )
            with self._lock:
                self._items[key] = replay
                self._making.pop(key, None)
                while len(self._items) > self.size:
                    self._items.popitem(last=False)
            return replay
