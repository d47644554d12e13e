"""Claiming the folder of a resumable distillation step (a dataset build, a training run).

Both keep a JSON record of what they are making in their folder. A rerun with the same
record resumes; one with another is refused, naming what differs; a folder that holds
anything else is someone's data and is never written into.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dilu._io import atomic_write_text
from dilu.errors import ConfigError

__all__ = ["claim_folder"]


def claim_folder(
    folder: Path,
    record: Path,
    plan: dict[str, Any],
    differences: Callable[[dict[str, Any]], list[str]],
    *,
    kind: str,
    held_as: str,
    resume: str,
) -> bool:
    """Create ``folder`` and write ``plan`` to ``record``, or find the same plan there.

    Args:
        folder: the step's folder.
        record: the plan's file inside it.
        plan: what the step makes (JSON-able).
        differences: the names of what a held plan has other than ``plan`` (empty: same).
        kind: what the folder holds, for messages ("training run", "dataset").
        held_as: how a held plan is named in a refusal ("a training run").
        resume: how to resume it, for the refusal.

    Returns:
        ``True`` when ``folder`` already held this plan (the step resumes).

    Raises:
        ConfigError: ``folder`` is a file, its record is unreadable or of another plan,
            or it holds other files and no record.
    """
    if folder.is_file():
        raise ConfigError(f"{folder} is a file; pass a folder for the {kind}")
    if record.exists():
        try:
            held = json.loads(record.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{record} is unreadable ({exc}); pass a new folder") from exc
        changed = differences(held)
        if changed:
            raise ConfigError(
                f"{folder} holds {held_as} with another {', '.join(changed)}; {resume}, or "
                "pass a new folder"
            )
        return True
    if folder.exists() and any(folder.iterdir()):
        raise ConfigError(f"{folder} is not empty and holds no {kind}; pass a new or empty folder")
    record.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(record, json.dumps(plan, indent=2))
    return False
