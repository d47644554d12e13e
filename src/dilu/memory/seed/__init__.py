"""The hand-written seed experiences shipped with dilu, which start every new memory.

Five real scenes from ``lane-4-density-2`` (non-protocol seeds), each with the
step-by-step reasoning a careful instructor would give: keeping speed, slowing
down behind a slower car, and changing lanes. ``scripts/make_seed_experiences.py``
regenerates the file from the simulator.
"""

from __future__ import annotations

from importlib import resources

from dilu.memory.exchange import iter_experiences
from dilu.types import Experience

__all__ = ["SEED_FILE", "load_seed_experiences"]

SEED_FILE = "seed_experiences.jsonl"
"""The seed file's name inside this package."""


def load_seed_experiences() -> list[Experience]:
    """The shipped seed experiences, in their fixed order (fresh objects on every call).

    Raises:
        ConfigError: the packaged file is missing or damaged (reinstall dilu).
    """
    source = resources.files(__name__).joinpath(SEED_FILE)
    with resources.as_file(source) as path:
        return list(iter_experiences(path))
